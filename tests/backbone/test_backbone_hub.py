"""Weights by name: torch hub cache, Hugging Face cache, download from a local HTTP server (no internet)."""

import errno
import io
import json
import socket
import threading
import warnings
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest
import torch
from backbone_fixtures import parse_backbone

from gaft.backbone import (
    BackboneConfig,
    RandomInitWarning,
    WeightsFormatError,
    WeightsNotFoundError,
    build_backbone,
    hub,
    resolve,
)
from gaft.backbone.hub import WeightsDownloadError, WeightsHashError
from gaft.errors import UserError

FILE = "dinov2_vits14_pretrain.pth"
URL_PATH = f"/dinov2/dinov2_vits14/{FILE}"


def release_bytes(seed: int = 0) -> bytes:
    """A random release-format checkpoint (tiny widths, 37×37 grid) as torch.save writes it."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RandomInitWarning)
        model = build_backbone("tiny", img_size=518, seed=seed)
    buffer = io.BytesIO()
    torch.save(model.state_dict(), buffer)
    return buffer.getvalue()


class Server:
    """A local release server: serves ``payload`` at URL_PATH, honours Range, can cut or fail on demand."""

    def __init__(self, payload: bytes) -> None:
        self.payload, self.cut_first, self.cut_always, self.ranges, self.status = payload, 0, 0, True, 200
        self.requests: list[dict] = []
        server = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):  # quiet
                pass

            def do_GET(self):
                server.requests.append({"path": self.path, "range": self.headers.get("Range")})
                if self.path != URL_PATH or server.status != 200:
                    self.send_error(404 if self.path != URL_PATH else server.status)
                    return
                start = 0
                rng = self.headers.get("Range")
                if rng and server.ranges:
                    start = int(rng.removeprefix("bytes=").split("-")[0])
                body = server.payload[start:]
                self.send_response(206 if start else 200)
                if start:
                    self.send_header("Content-Range", f"bytes {start}-{len(server.payload) - 1}/{len(server.payload)}")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                cut = server.cut_always or (server.cut_first if len(server.requests) == 1 else 0)
                self.wfile.write(body[:cut] if cut else body)  # a cut: fewer bytes than announced, then close
                self.close_connection = True

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.thread = threading.Thread(target=self.httpd.serve_forever, kwargs={"poll_interval": 0.02}, daemon=True)
        self.thread.start()
        self.base = f"http://127.0.0.1:{self.httpd.server_address[1]}/dinov2"

    def close(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()


@pytest.fixture(scope="module")
def payload():
    return release_bytes()


@pytest.fixture
def env(tmp_path, monkeypatch):
    """An empty torch hub cache and Hugging Face cache, online, nothing remembered."""
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))
    for name in ("GAFT_OFFLINE", "HF_HUB_OFFLINE", hub.ACCEPT_ENV, hub.BASE_URL_ENV, "http_proxy", "HTTP_PROXY"):
        monkeypatch.delenv(name, raising=False)
    constants = pytest.importorskip("huggingface_hub.constants")
    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path / "hf"))
    resolve.forget()
    yield tmp_path
    resolve.forget()


@pytest.fixture
def server(payload, env, monkeypatch):
    srv = Server(payload)
    monkeypatch.setenv(hub.BASE_URL_ENV, srv.base)
    yield srv
    srv.close()


def cached_file(env):
    return env / "torch" / "hub" / "checkpoints" / FILE


def test_release_names_and_urls():
    assert hub.release_file_name("dinov2_vitb14_reg") == "dinov2_vitb14_reg4_pretrain.pth"
    assert hub.release_url("dinov2_vitl14_reg").endswith("/dinov2_vitl14/dinov2_vitl14_reg4_pretrain.pth")
    assert hub.release_url("dinov2_vits14") == "https://dl.fbaipublicfiles.com/dinov2/dinov2_vits14/" + FILE


def test_torch_hub_cache_is_found_offline_and_locked(env, payload, monkeypatch):
    file = cached_file(env)
    file.parent.mkdir(parents=True)
    file.write_bytes(payload)
    monkeypatch.setenv("GAFT_OFFLINE", "1")
    config = BackboneConfig(name="tiny", weights="dinov2_vits14", img_size=28)
    model = config.build()
    assert model.pos_embed_grid == (37, 37)
    import hashlib

    sha = hashlib.sha256(payload).hexdigest()
    assert json.loads(hub.lock_path(file).read_text())["sha256"] == sha  # locked on first use
    record = config.identity().record()
    assert record["weights"] == FILE and record["weights_sha256"] == sha == config.weights_hash()
    assert resolve.resolve_weights("dinov2_vits14").source == "torch hub cache"


def test_download_is_atomic_locked_and_then_cached(server, env, payload):
    found = resolve.resolve_weights("dinov2_vits14", progress=False)
    assert found.source == "download" and found.path == cached_file(env)
    assert found.path.read_bytes() == payload
    assert not found.path.with_name(FILE + ".partial").exists()
    assert json.loads(hub.lock_path(found.path).read_text())["source"] == server.base + URL_PATH[len("/dinov2"):]
    resolve.forget()
    assert resolve.resolve_weights("dinov2_vits14").source == "torch hub cache"
    assert len(server.requests) == 1  # the second resolution read the cache


@pytest.mark.parametrize("ranges", [True, False], ids=["resumed", "restarted"])
def test_cut_connection_resumes_or_restarts(server, env, payload, ranges):
    server.cut_first, server.ranges = 5000, ranges
    found = resolve.resolve_weights("dinov2_vits14", progress=False)
    assert found.path.read_bytes() == payload
    assert [r["range"] for r in server.requests] == [None, "bytes=5000-"]  # the second request asked to resume


def test_partial_file_never_looks_complete_and_is_resumed_later(server, env, payload):
    server.cut_always = 3000
    with pytest.raises(WeightsDownloadError, match=r"broke 4 times.*\.partial keeps what arrived"):
        resolve.resolve_weights("dinov2_vits14", progress=False)
    file = cached_file(env)
    # every attempt resumed where the last one broke off; what arrived is kept, under the partial name only
    assert [r["range"] for r in server.requests] == [None, "bytes=3000-", "bytes=6000-", "bytes=9000-"]
    assert not file.exists() and file.with_name(FILE + ".partial").stat().st_size == 12000
    server.cut_always, server.requests = 0, []
    assert resolve.resolve_weights("dinov2_vits14", progress=False).path.read_bytes() == payload
    assert server.requests[0]["range"] == "bytes=12000-"


def test_changed_file_is_refused_unless_accepted(server, env, payload, monkeypatch):
    file = resolve.resolve_weights("dinov2_vits14", progress=False).path
    file.write_bytes(release_bytes(seed=1))  # another file under the same name
    resolve.forget()
    with pytest.raises(WeightsHashError, match=r"recorded .*GAFT_ACCEPT_NEW_WEIGHTS=1") as info:
        BackboneConfig(name="tiny", weights="dinov2_vits14").build()
    assert isinstance(info.value, UserError) and str(hub.lock_path(file)) in str(info.value)
    monkeypatch.setenv(hub.ACCEPT_ENV, "1")
    resolve.forget()
    resolve.resolve_weights("dinov2_vits14")
    import hashlib

    assert json.loads(hub.lock_path(file).read_text())["sha256"] == hashlib.sha256(file.read_bytes()).hexdigest()


@pytest.mark.parametrize("how", ["config", "GAFT_OFFLINE", "HF_HUB_OFFLINE"])
def test_offline_never_touches_the_network_and_says_where_to_put_the_file(server, env, monkeypatch, how):
    if how != "config":
        monkeypatch.setenv(how, "1")
    config = BackboneConfig(name="tiny", weights="dinov2_vits14", offline=how == "config")
    with pytest.raises(WeightsNotFoundError) as info:
        config.build()
    message = str(info.value)
    assert f"put it at {cached_file(env)}" in message and server.base + "/dinov2_vits14/" + FILE in message
    assert server.requests == []
    with pytest.raises(WeightsNotFoundError, match="not in the Hugging Face cache and gaft is offline"):
        resolve.resolve_weights("facebook/dinov2-small", offline=True)


def test_http_error_and_no_network(server, env, monkeypatch):
    server.status = 503
    with pytest.raises(WeightsDownloadError, match=rf"HTTP 503 .*put it at {cached_file(env)}"):
        resolve.resolve_weights("dinov2_vits14", progress=False)
    assert not cached_file(env).exists() and not cached_file(env).with_name(FILE + ".partial").exists()
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    sock.close()  # nothing listens there
    monkeypatch.setenv(hub.BASE_URL_ENV, f"http://127.0.0.1:{port}/dinov2")
    with pytest.raises(WeightsDownloadError, match="cannot reach http://127.0.0.1"):
        resolve.resolve_weights("dinov2_vits14", progress=False)


def test_disk_full(server, env, monkeypatch):
    monkeypatch.setattr(hub.shutil, "disk_usage", lambda path: type("Usage", (), {"free": 10})())
    with pytest.raises(WeightsDownloadError, match="MiB free, the file needs .*TORCH_HOME"):
        resolve.resolve_weights("dinov2_vits14", progress=False)
    monkeypatch.undo()
    monkeypatch.setenv("TORCH_HOME", str(env / "torch"))
    monkeypatch.setenv(hub.BASE_URL_ENV, server.base)

    class Full(io.BytesIO):
        def write(self, data):
            raise OSError(errno.ENOSPC, "No space left on device")

    real_open = open
    monkeypatch.setattr(hub, "open", lambda path, mode="r", *a, **k: Full() if "b" in mode and "partial" in str(
        path) else real_open(path, mode, *a, **k), raising=False)
    with pytest.raises(WeightsDownloadError, match="disk of .* is full"):
        resolve.resolve_weights("dinov2_vits14", progress=False)


def test_wrong_format_cache_file_and_download(server, env):
    file = cached_file(env)
    file.parent.mkdir(parents=True)
    file.write_text("<html>proxy login</html>")
    with pytest.raises(WeightsFormatError, match=r"torch hub cache\) is not a torch checkpoint; delete it"):
        resolve.resolve_weights("dinov2_vits14")
    file.unlink()
    server.payload = b"<html>error</html>"
    with pytest.raises(WeightsDownloadError, match="did not serve a torch checkpoint"):
        resolve.resolve_weights("dinov2_vits14", progress=False)
    assert not file.exists() and not file.with_name(FILE + ".partial").exists()


def test_hugging_face_cache_by_preset_name_and_hub_id(env, payload, monkeypatch):
    snapshot = env / "hf" / "models--facebook--dinov2-small" / "snapshots" / "abc123"
    snapshot.mkdir(parents=True)
    (snapshot / "pytorch_model.bin").write_bytes(payload)
    (snapshot.parents[1] / "refs").mkdir()
    (snapshot.parents[1] / "refs" / "main").write_text("abc123")
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    found = resolve.resolve_weights("dinov2_vits14")  # no torch hub file: the Hugging Face cache
    assert (found.source, found.path, found.label) == ("hugging face cache", snapshot, "facebook/dinov2-small")
    by_id = BackboneConfig(name="tiny", weights="facebook/dinov2-small")
    assert by_id.build().pos_embed_grid == (37, 37)
    assert by_id.identity().record()["weights"] == "facebook/dinov2-small"


def test_unknown_name_lists_release_names(env):
    with pytest.raises(WeightsNotFoundError, match=r"neither a release name \(dinov2_vits14, .*dinov2_vitl14_reg\)"):
        BackboneConfig(name="tiny", weights="dinov2_vitg14").build()


def test_hub_id_downloaded_by_huggingface_hub(env, payload, monkeypatch):
    huggingface_hub = pytest.importorskip("huggingface_hub")
    from huggingface_hub.errors import EntryNotFoundError

    snapshot = env / "hf-download" / "snapshot"
    asked = []

    def fake_download(repo_id, filename, **kwargs):  # stands in for the network
        asked.append(filename)
        if filename == "model.safetensors":
            raise EntryNotFoundError("no safetensors in this repository")
        snapshot.mkdir(parents=True, exist_ok=True)
        (snapshot / filename).write_bytes(payload if filename.endswith(".bin") else b"{}")
        return str(snapshot / filename)

    monkeypatch.setattr(huggingface_hub, "hf_hub_download", fake_download)
    found = resolve.resolve_weights("facebook/dinov2-small")
    assert (found.source, found.path, found.label) == ("hugging face hub", snapshot, "facebook/dinov2-small")
    assert asked == ["model.safetensors", "pytorch_model.bin", "config.json"]


def test_names_and_offline_are_command_line_values(env, payload):
    file = cached_file(env)
    file.parent.mkdir(parents=True)
    file.write_bytes(payload)
    config = parse_backbone(["--backbone.name", "tiny", "--backbone.weights", "dinov2_vits14",
                             "--backbone.offline", "true"])
    assert config == BackboneConfig(name="tiny", weights="dinov2_vits14", offline=True)
    assert config.build().pos_embed_grid == (37, 37)  # from the torch hub cache, no path typed


def test_read_only_cache_is_used_unlocked(env, payload, monkeypatch):
    file = cached_file(env)
    file.parent.mkdir(parents=True)
    file.write_bytes(payload)

    def refuse(path, data):
        raise PermissionError(13, "Permission denied", str(path))

    monkeypatch.setattr(hub, "atomic_write", refuse)
    with pytest.warns(UserWarning, match=r"cannot write the weights lock .*used unlocked"):
        assert resolve.resolve_weights("dinov2_vits14", offline=True).path == file
