"""Follow-ups of the deployment side: detect's manifests through the one manifest reader, bundles fixed to their
working grid, and the adapter sidecar check of ``gaft probe fit`` and ``gaft export``."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from manifest_fixtures import LATIN1

from gaft.deploy.sources import Manifest, SourceError, open_source

pytestmark = pytest.mark.usefixtures("one_thread")


def _images(root: Path, n: int = 3) -> list[str]:
    (root / "images").mkdir(parents=True, exist_ok=True)
    names = []
    for i in range(n):
        cv2.imwrite(str(root / "images" / f"f{i}.png"), np.full((20, 24, 3), 50 * i, np.uint8))
        names.append(f"images/f{i}.png")
    return names


# detect's manifest source reads through gaft.data.manifest ------------------------------------------


def test_detect_manifest_reads_hazard_and_traversal_forms_with_their_columns(tmp_path):
    names = _images(tmp_path)
    (tmp_path / "manifest.csv").write_bytes(
        ("\ufeffpath,label,scenario,sequence,frame_id,timestamp,extra\n"
         f"{names[0]},0,,s1,a,10.5,x\n\n{names[1]},1,cliff,s1,,11,y\n").encode())
    source = open_source(tmp_path)
    assert isinstance(source, Manifest) and source.total == 2 and source.has_labels and source.has_timestamps
    frames = list(source)
    assert [(f.name, f.label, f.scenario, f.sequence, f.timestamp) for f in frames] == [
        ("a", 0, "", "s1", 10.5), (names[1], 1, "cliff", "s1", 11.0)]  # frame_id falls back on the path
    assert frames[1].rgb.shape == (20, 24, 3) and int(frames[1].rgb[0, 0, 0]) == 50
    traversal = tmp_path / "trav.csv"
    traversal.write_text(f"rgb,depth,timestamp\n{names[2]},d.png,\n")
    (frame,) = list(open_source(traversal))
    assert (frame.name, frame.label, frame.timestamp) == (names[2], None, None)


def test_detect_manifest_problems_are_located_lines(tmp_path):
    names = _images(tmp_path)
    file = tmp_path / "m.csv"
    file.write_bytes(b"path,label,timestamp\n" + f"{names[0]},0,1\n".encode() + LATIN1 + b",1,2\n"
                     + f"{names[1]},2,nan\n{names[2]},1\n".encode())
    with pytest.raises(SourceError) as info:
        open_source(file)
    text = str(info.value)
    assert text.startswith(f"4 problem(s) in {file}:")
    assert f"{file}:3: not UTF-8 text (byte 0xe9" in text  # the Latin-1 line, with its first bad byte
    assert f"{file}:4: timestamp 'nan' is not a finite number of seconds" in text
    assert f"{file}:4: label must be 0 or 1, got '2'" in text
    assert f"{file}:5: expected 3 fields, got 2" in text
    file.write_text("path,path\na.png,b.png\n")  # a single problem stays one line
    with pytest.raises(SourceError, match=rf"^{file}:1: repeated column\(s\) path;"):
        open_source(file)
    with pytest.raises(SourceError, match=rf"^{tmp_path / 'gone.csv'}: manifest not found$"):
        Manifest(tmp_path / "gone.csv")
    (tmp_path / "empty.csv").write_text("")
    with pytest.raises(SourceError, match=r"empty\.csv:1: empty file"):
        open_source(tmp_path / "empty.csv")
    (tmp_path / "header.csv").write_text("path,label\n")
    with pytest.raises(SourceError, match=r"header\.csv: no rows"):
        open_source(tmp_path / "header.csv")


def test_detect_manifest_keeps_paths_below_its_folder_unless_allowed(tmp_path):
    names = _images(tmp_path / "store")
    inner = tmp_path / "set"
    inner.mkdir()
    (inner / "manifest.csv").write_text(f"path\n../store/{names[0]}\n../store/{names[1]}\n")
    with pytest.raises(SourceError, match=r"manifest\.csv:2: path '\.\./store/images/f0\.png' leaves the "
                                          r"manifest's folder.*\(and 1 more row\).*--allow_outside_root true"):
        open_source(inner)
    frames = list(open_source(inner, allow_outside_root=True))
    assert [f.error for f in frames] == [None, None] and frames[1].rgb is not None


# a bundle's network is fixed to its working grid; HazardDetector resizes every frame to it ---------


@pytest.fixture(scope="module")
def tiny_bundle(tmp_path_factory) -> Path:
    """A bundle of a random 2-block ViT at 28 px whose stored position grid (3×3) is not its working grid (2×2)."""
    import torch

    from gaft.backbone.vit import VisionTransformer
    from gaft.data.preprocess import IMAGENET_MEAN, IMAGENET_STD
    from gaft.deploy.bundle import write_bundle
    from gaft.deploy.network import DetectorNetwork

    torch.manual_seed(0)
    backbone = VisionTransformer(img_size=28, patch_size=14, embed_dim=32, depth=2, num_heads=2,
                                 layerscale_init=1.0, pos_embed_grid=(3, 3))
    weight = torch.randn(32, generator=torch.Generator().manual_seed(1))
    network = DetectorNetwork(backbone, weight, torch.zeros(1)).eval()
    return write_bundle(tmp_path_factory.mktemp("bundle"), network, name="tiny", adapter=None,
                        probe={"threshold": 0.0, "threshold_by": "cv", "estimate": {}},
                        preprocess={"size": 28, "crop": 448, "mean": IMAGENET_MEAN.tolist(),
                                    "std": IMAGENET_STD.tolist()},
                        provenance={"test": True})


def test_bundle_records_its_stored_grid_and_its_network_refuses_another_grid(tiny_bundle):
    import torch

    from gaft.deploy.bundle import BundleError, build_network, read_bundle
    from gaft.deploy.schema import DETECTOR_SCHEMA, validate

    bundle = read_bundle(tiny_bundle)
    assert bundle.record["backbone"]["architecture"]["pos_embed_grid"] == [3, 3]
    network = build_network(bundle)
    assert network.backbone.pos_embed_grid == (3, 3) and network.backbone.fixed_grid == (2, 2)
    logit, heatmap = network(torch.zeros(2, 3, 28, 28))
    assert logit.shape == (2,) and heatmap.shape == (2, 2, 2)
    with pytest.raises(ValueError, match=r"fixed to a 2x2 patch grid \(28x28 px\); got 42x28: resize the input"):
        network(torch.zeros(1, 3, 42, 28))
    arch = {**bundle.record["backbone"]["architecture"], "pos_embed_grid": [3, 0]}
    bad = {**bundle.record, "backbone": {**bundle.record["backbone"], "architecture": arch}}
    with pytest.raises(BundleError, match=r"key 'backbone.architecture.pos_embed_grid': expected a list of 2 "
                                          r"values, each an integer >= 1, got \[3, 0\]"):
        validate(bad, DETECTOR_SCHEMA, "detector.json", BundleError)


def test_detector_resizes_frames_of_any_size_to_the_bundle_grid(tiny_bundle):
    from gaft.deploy.detector import HazardDetector

    detector = HazardDetector.load(tiny_bundle)
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 256, (70, 70, 3), dtype=np.uint8)  # square: the crop is the whole frame
    by_hand = cv2.resize(frame, (28, 28), interpolation=cv2.INTER_AREA)
    wide = rng.integers(0, 256, (36, 50, 3), dtype=np.uint8)  # bottom-centre square crop, then the resize
    wide_by_hand = cv2.resize(wide[:, 7:43], (28, 28), interpolation=cv2.INTER_AREA)
    got = detector([frame, wide]).probability
    want = detector([by_hand, wide_by_hand]).probability
    # the same pixels reach the network by two paths (batched with other frames): a tolerance, not bits
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-5)
    assert detector(frame).heatmap.shape == (1, 2, 2)


# gaft probe fit and gaft export refuse an adapter file without its JSON record ---------------------

CONFIGS = Path(__file__).resolve().parents[2] / "configs" / "probe"


@pytest.fixture(scope="module")
def lone_adapter(tmp_path_factory) -> dict[str, Path]:
    """A LoRA adapter file whose ``.json`` record was not copied beside it, and a small hazard set."""
    from hazard_fixtures import make_hazard_set

    from gaft.adapters import ADAPTERS
    from gaft.adapters.io import json_path, save_adapter
    from gaft.backbone import BackboneConfig

    base = tmp_path_factory.mktemp("lone")
    backbone = BackboneConfig(name="tiny", img_size=42)
    with pytest.warns(Warning):  # random initialisation
        adapter = ADAPTERS.build({"name": "lora_qkv", "init_args": {"r": 2}}).inject(backbone.build())
    path = save_adapter(base / "lora.safetensors", adapter, backbone)
    json_path(path).unlink()
    return {"adapter": path, "hazard": make_hazard_set(base / "hazard", {"log": 2, "protrusion": 2}, normals=4)}


def _missing_json_line(command: str, adapter: Path) -> str:
    return (f"gaft {command}: {adapter.with_suffix('.json')}: missing, the JSON record of the adapter file {adapter} "
            "(what it was trained on); copy it beside the .safetensors, or pass --allow_adapter_without_json true "
            "to trust the record in the file's header")


def _own_lines(capsys) -> list[str]:
    """stderr without Lightning's ``INFO: GPU available ...`` lines of the Trainer (built before the run)."""
    lines = capsys.readouterr().err.strip().splitlines()
    assert not any("Traceback" in line for line in lines)
    return [line for line in lines if not line.startswith("INFO: ")]


@pytest.mark.filterwarnings("ignore::gaft.backbone.RandomInitWarning")
def test_probe_fit_refuses_an_adapter_without_its_json_before_extracting(lone_adapter, tmp_path, monkeypatch,
                                                                         capsys, plain_argv):
    from gaft.backbone import VisionTransformer
    from gaft.cli import main

    def no_forward(*args, **kwargs):
        raise AssertionError("the features were extracted before the adapter's record was checked")

    monkeypatch.setattr(VisionTransformer, "forward", no_forward)
    out = tmp_path / "a_file"
    out.write_text("not a folder")
    args = ["probe", "fit", "--config", str(CONFIGS / "gaft.yaml"), "--data.root", str(lone_adapter["hazard"]),
            "--data.size", "42", "--data.num_workers", "0", "--model.backbone.name", "tiny",
            "--model.backbone.img_size", "42", "--model.method", "gaft_qkv", "--model.cache_dir",
            str(tmp_path / "cache"), "--trainer.accelerator", "cpu", "--out", str(out),
            "--model.adapter", str(lone_adapter["adapter"]), "--model.run", "0"]
    assert main(args) == 2
    assert _own_lines(capsys) == [_missing_json_line("probe fit", lone_adapter["adapter"])]
    # trusted with the flag: the run goes on to its next check (--out is a file), still before any forward
    assert main([*args, "--allow_adapter_without_json", "true"]) == 2
    assert _own_lines(capsys) == [f"gaft probe fit: --out {out}: is a file, not a folder"]


@pytest.mark.filterwarnings("ignore::gaft.backbone.RandomInitWarning")
def test_export_refuses_an_adapter_without_its_json(lone_adapter, tmp_path, capsys, plain_argv):
    from gaft.cli import main

    args = ["export", "--backbone.name", "tiny", "--backbone.img_size", "42", "--adapter",
            str(lone_adapter["adapter"]), "--probe", str(tmp_path / "probe"), "--out", str(tmp_path / "detector")]
    assert main(args) == 2
    assert capsys.readouterr().err.strip().splitlines() == [_missing_json_line("export", lone_adapter["adapter"])]
    assert not (tmp_path / "detector").exists()
    # trusted with the flag: the export goes on and meets the next problem, the missing probe
    assert main([*args, "--allow_adapter_without_json", "true"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("gaft export: ") and "probe" in err[0] and ".json: missing" not in err[0]
