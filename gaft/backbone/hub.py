"""Release weights in the torch hub cache: where they live, their download, and their hash lock.

Meta's ``hubconf`` downloads ``{base}/{arch}/{file}`` (``dinov2_vits14/dinov2_vits14_pretrain.pth``,
``dinov2_vits14/dinov2_vits14_reg4_pretrain.pth``) into ``torch.hub.get_dir()/checkpoints``
(``$TORCH_HOME/hub/checkpoints``, by default ``~/.cache/torch/hub/checkpoints``); gaft uses the same
names and place, so a file fetched by ``torch.hub.load`` is found and one fetched by gaft serves
``torch.hub`` too.

A download goes to ``FILE.partial`` and is renamed only when complete (a partial file never looks
like weights); a cut connection resumes with an HTTP ``Range`` request, or restarts where the server
ignores it. Meta publishes no hashes, so the SHA-256 of what was downloaded is written beside it
(``FILE.lock.json``) and a later file whose hash differs is refused unless accepted
(``GAFT_ACCEPT_NEW_WEIGHTS=1``); a file that torch.hub put there is locked on first use. Only the
standard library talks to the network (``urllib``). docs/method.md §14 D5.6.
"""

from __future__ import annotations

import contextlib
import errno
import http.client
import json
import os
import shutil
import sys
import time
import urllib.error
import urllib.request
import warnings
from collections.abc import Iterator
from pathlib import Path

import torch

from gaft.errors import UserError
from gaft.io import atomic_write, file_sha256

RELEASE_BASE_URL = "https://dl.fbaipublicfiles.com/dinov2"  # _DINOV2_BASE_URL of Meta's hubconf
BASE_URL_ENV = "GAFT_DINOV2_URL"  # a mirror of that folder (same layout)
ACCEPT_ENV = "GAFT_ACCEPT_NEW_WEIGHTS"
CHUNK = 1 << 20
ATTEMPTS = 4  # one download and three resumes after a cut connection


class WeightsDownloadError(UserError, OSError):
    """A download that could not complete: no network, an HTTP error, a full disk."""


class WeightsHashError(UserError, ValueError):
    """A weights file whose SHA-256 is not the one its lock recorded."""


def release_file_name(name: str) -> str:
    """``dinov2_vits14`` → ``dinov2_vits14_pretrain.pth``; ``dinov2_vits14_reg`` → ``..._reg4_pretrain.pth``."""
    arch = name.removesuffix("_reg")
    return f"{arch}_reg4_pretrain.pth" if name.endswith("_reg") else f"{arch}_pretrain.pth"


def release_url(name: str) -> str:
    """The release URL Meta's ``hubconf`` downloads for preset ``name`` (base overridable by ``GAFT_DINOV2_URL``)."""
    base = os.environ.get(BASE_URL_ENV) or RELEASE_BASE_URL
    return f"{base.rstrip('/')}/{name.removesuffix('_reg')}/{release_file_name(name)}"


def checkpoints_dir() -> Path:
    """torch hub's checkpoint folder (``$TORCH_HOME/hub/checkpoints``; ``torch.hub.set_dir`` honoured)."""
    return Path(torch.hub.get_dir()) / "checkpoints"


def lock_path(path: Path) -> Path:
    return path.with_name(path.name + ".lock.json")


def _truthy(value: str | None) -> bool:
    return (value or "").strip().lower() in ("1", "true", "yes", "on")


def check_lock(path: Path, *, source: str = "", accept_new: bool = False) -> str:
    """The file's SHA-256, checked against its lock (written when there is none); returns the hash.

    Raises :class:`WeightsHashError` when the lock records another hash, unless ``accept_new`` or
    ``GAFT_ACCEPT_NEW_WEIGHTS=1``, which rewrite the lock.
    """
    sha = file_sha256(path)
    lock = lock_path(path)
    recorded = None
    if lock.is_file():
        try:
            recorded = json.loads(lock.read_text()).get("sha256")
        except (json.JSONDecodeError, UnicodeDecodeError, AttributeError) as exc:
            raise WeightsHashError(f"{lock}: not a weights lock (invalid JSON: {exc}); delete it to lock the file "
                                   "anew") from exc
    if recorded == sha:
        return sha
    if recorded is not None and not (accept_new or _truthy(os.environ.get(ACCEPT_ENV))):
        raise WeightsHashError(
            f"{path} has SHA-256 {sha}, but {lock.name} beside it recorded {recorded}: the file changed since "
            f"it was first used, and records made with it (adapters, caches, bundles) name the old one. If the "
            f"new file is intended, set {ACCEPT_ENV}=1 (or delete {lock}) and run again")
    record = {"file": path.name, "sha256": sha, "size": path.stat().st_size, "source": source,
              "locked": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    try:
        atomic_write(lock, json.dumps(record, indent=1) + "\n")
    except OSError as exc:  # a read-only shared cache still serves; the records hold the hash anyway
        warnings.warn(f"cannot write the weights lock {lock} ({exc}); {path.name} is used unlocked", stacklevel=2)
    return sha


def looks_like_torch_file(path: Path) -> bool:
    """A torch.save file starts as a zip archive (``PK``) or a pickle (``0x80``); an HTML error page does not."""
    with open(path, "rb") as handle:
        head = handle.read(4)
    return head.startswith(b"PK\x03\x04") or head[:1] == b"\x80"


@contextlib.contextmanager
def _exclusive(path: Path) -> Iterator[None]:
    """One download of ``path`` at a time across processes (a study's parallel steps); no-op without fcntl."""
    try:
        import fcntl
    except ImportError:  # not POSIX
        yield
        return
    with open(path.with_name(path.name + ".download-lock"), "a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def download(url: str, path: Path, *, progress: bool = True, timeout: float = 60.0) -> str:
    """Download ``url`` to ``path`` atomically (via ``path.partial``, resumable); lock and return its SHA-256."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with _exclusive(path):
        if path.is_file():  # another process finished it while this one waited
            return check_lock(path, source=url)
        partial = path.with_name(path.name + ".partial")
        if progress:
            print(f"gaft: downloading {url} to {path}", file=sys.stderr, flush=True)
        for _ in range(ATTEMPTS):
            try:
                if _fetch(url, partial, path, progress=progress, timeout=timeout):
                    break
            except _Cut as cut:
                problem = str(cut)
            else:
                problem = "the server refused to resume"
        else:
            raise WeightsDownloadError(
                f"downloading {url}: the connection broke {ATTEMPTS} times ({problem}); {partial} keeps what "
                "arrived and the next run resumes from it")
        if not looks_like_torch_file(partial):
            partial.unlink()
            raise WeightsDownloadError(f"{url} did not serve a torch checkpoint (an error page?); nothing was kept")
        os.replace(partial, path)
    return check_lock(path, source=url)


class _Cut(Exception):
    """The connection ended before the announced length."""


def _fetch(url: str, partial: Path, final: Path, *, progress: bool, timeout: float) -> bool:
    """One request: resume ``partial`` where it ends (``Range``), or restart; True when complete."""
    have = partial.stat().st_size if partial.is_file() else 0
    request = urllib.request.Request(url, headers={"Range": f"bytes={have}-"} if have else {})
    try:
        response = urllib.request.urlopen(request, timeout=timeout)
    except urllib.error.HTTPError as exc:
        if exc.code == 416 and have:  # the range starts at or past the end: start again
            partial.unlink()
            return False
        raise WeightsDownloadError(f"downloading {url}: HTTP {exc.code} {exc.reason}; download it by other means "
                                   f"and put it at {final}") from None
    except (urllib.error.URLError, TimeoutError, ConnectionError) as exc:
        reason = getattr(exc, "reason", exc)
        raise WeightsDownloadError(
            f"cannot reach {url} ({reason}); on a machine without network download it elsewhere and put it at "
            f"{final}, or pass the file's path as the weights") from None
    with response:
        resumed = have > 0 and response.status == 206
        start = have if resumed else 0
        length = response.headers.get("Content-Length")
        total = start + int(length) if length is not None else None
        _check_space(partial.parent, (total or 0) - start, url)
        return _copy(response, partial, start, total, url, progress)


def _check_space(folder: Path, needed: int, url: str) -> None:
    free = shutil.disk_usage(folder).free
    if needed > free:
        raise WeightsDownloadError(f"downloading {url}: {folder} has {free / 2**20:.0f} MiB free, the file needs "
                                   f"{needed / 2**20:.0f} MiB; free space or set TORCH_HOME to another disk")


def _copy(response, partial: Path, start: int, total: int | None, url: str, progress: bool) -> bool:
    done = start
    bar = _progress(total, start, partial.name) if progress else None
    try:
        with open(partial, "r+b" if start else "wb") as out:
            out.seek(start)
            out.truncate()
            while True:
                try:
                    chunk = response.read(CHUNK)
                except (OSError, http.client.HTTPException) as exc:  # reset, timeout, IncompleteRead
                    raise _Cut(str(exc) or type(exc).__name__) from None
                if not chunk:
                    break
                out.write(chunk)
                done += len(chunk)
                if bar is not None:
                    bar.update(len(chunk))
            out.flush()
            os.fsync(out.fileno())
    except OSError as exc:
        if exc.errno == errno.ENOSPC:
            raise WeightsDownloadError(f"downloading {url}: the disk of {partial} is full; free space or set "
                                       "TORCH_HOME to another disk, and run again to resume") from None
        raise
    finally:
        if bar is not None:
            bar.close()
    if total is not None and done < total:
        raise _Cut(f"{done} of {total} bytes")
    return True


def _progress(total: int | None, start: int, name: str):
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    return tqdm(total=total, initial=start, unit="B", unit_scale=True, unit_divisor=1024, desc=name,
                file=sys.stderr, disable=None)
