"""User errors are messages, not tracebacks: every command given a broken input ends with one located line.

Each case runs ``gaft.cli.main(ARGV)``, as ``python -m gaft ARGV`` does, and checks the exit status, that stderr
names the file or key on one ``gaft COMMAND:`` line, and that no traceback was printed. The cases share one
interpreter (importing Lightning costs seconds per process); one case also runs as ``python -m gaft`` in a
process of its own, the entry point a user types.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from synth_fixtures import tiny_dataset

from gaft.evaluation.features import save_features, synthetic_feature_table

REPO = Path(__file__).resolve().parents[1]
TINY = ["--data.size", "42", "--model.backbone.img_size", "42", "--data.num_workers", "0"]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return tiny_dataset(tmp_path_factory)


def _write_files(where: Path) -> Path:
    """The broken inputs of the command cases: a plain file, empty and cut-short checkpoints, a junk adapter
    and a ``.npy`` renamed ``.npz``."""
    (where / "a_file").write_text("x")
    (where / "empty.ckpt").write_bytes(b"")
    (where / "cut_short.ckpt").write_bytes(b"PK\x03\x04\x14\x00 cut short")
    (where / "junk.safetensors").write_bytes(b"junk")
    np.save(where / "features.npy", np.zeros((3, 4)))
    (where / "features.npy").rename(where / "renamed.npz")
    return where


@pytest.fixture()
def files(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    return _write_files(tmp_path)


def gaft(*argv: str, cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1", "CUDA_VISIBLE_DEVICES": ""}
    return subprocess.run([sys.executable, "-m", "gaft", *argv], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=300)


def _cases(tiny):
    c = REPO / "configs"
    hz, tr = str(tiny / "hazard"), str(tiny / "traversal")
    fit = ["fit", "--config", str(c / "gaft/demo.yaml"), "--data.num_workers", "0", "--trainer.max_epochs", "1"]
    frozen = ["test", "--config", str(c / "probe/demo_frozen.yaml"), *TINY]
    return {
        "fit: missing data root": ([*fit, "--data.root", "/nonexistent"], "/nonexistent/manifest.csv"),
        "fit: 0-byte checkpoint": ([*fit, "--data.root", tr, "--ckpt_path", "empty.ckpt"], "empty.ckpt"),
        "fit: cut-short checkpoint": ([*fit, "--data.root", tr, "--ckpt_path", "cut_short.ckpt"], "cut_short.ckpt"),
        "test: missing hazard set": ([*frozen, "--data.root", "/nonexistent"], "/nonexistent/manifest.csv"),
        "test: garbage adapter file": (["test", "--config", str(c / "probe/gaft.yaml"), *TINY, "--data.root", hz,
                                        "--model.backbone.name", "tiny", "--model.adapter", "junk.safetensors",
                                        "--model.method", "gaft_qkv", "--model.run", "0"], "junk.safetensors"),
        "test: out_dir is a file": ([*frozen, "--data.root", hz, "--model.out_dir", "a_file"], "a_file"),
        "predict: out_dir is a file": (["predict", *frozen[1:], "--data.root", hz, "--model.out_dir", "a_file"],
                                       "a_file"),
        "supervised: missing hazard set": (["supervised", "--config", str(c / "baselines/demo_sup_lora_qkv.yaml"),
                                            "--data.root", "/nonexistent"], "/nonexistent/manifest.csv"),
        "loso: .npy renamed .npz": (["loso", "--features", "renamed.npz", "--out", "o"], "renamed.npz"),
        "prior: out is a file": (["prior", "--data", tr, "--out", "a_file"], "a_file"),
        "synth: out below a file": (["synth", "--out", "a_file/x", "--preset", "tiny"], "a_file/x"),
        "report: no run directory": (["report", "/nonexistent", "--out", "r"], "/nonexistent"),
        "study: missing study file": (["study", "--config", "/nonexistent.yaml"], "/nonexistent.yaml"),
        "data index: missing root": (["data", "index", "/nonexistent"], "/nonexistent"),
    }


CASES = ["fit: missing data root", "fit: 0-byte checkpoint", "fit: cut-short checkpoint", "test: missing hazard set",
         "test: garbage adapter file", "test: out_dir is a file", "predict: out_dir is a file",
         "supervised: missing hazard set", "loso: .npy renamed .npz", "prior: out is a file",
         "synth: out below a file", "report: no run directory", "study: missing study file",
         "data index: missing root"]


@pytest.mark.parametrize("case", CASES)
def test_a_broken_input_is_one_located_message(case, tiny, batch):
    """Each case through ``gaft.cli.main`` in the batch interpreter; ``python -m gaft`` itself is the next test."""
    argv, where = _cases(tiny)[case]
    err = batch[case]["stderr"]
    assert batch[case]["rc"] not in (0, 99), err
    assert "Traceback" not in err and 'File "' not in err and where in err, err
    assert len([line for line in err.splitlines() if line.startswith(f"gaft {argv[0]}")]) == 1, err


def test_python_dash_m_gaft_gives_the_one_line(tiny, files):
    """The entry point a user runs, in a process of its own: one located line, and nothing that a logging handler
    or a warning wrote beside it is a traceback."""
    argv, where = _cases(tiny)["fit: missing data root"]
    done = gaft(*argv, cwd=files)
    assert done.returncode == 2 and "Traceback" not in done.stderr and where in done.stderr, done.stderr
    assert len([line for line in done.stderr.splitlines() if line.startswith("gaft fit")]) == 1, done.stderr


def test_debug_lets_the_error_through(batch):
    """With ``--debug`` main() raises the error itself, which Python prints as a traceback."""
    result = batch["fit: missing data root, --debug"]
    assert result["rc"] == 99 and "DatasetError" in result["stderr"], result


def test_a_feature_file_that_is_fine_still_runs(batch):
    assert batch["loso: a fine feature file"]["rc"] == 0, batch["loso: a fine feature file"]["stderr"]


# --- one interpreter, many cases: `gaft.cli.main` per case in a single subprocess --------------------------
# Starting Python and importing Lightning costs seconds; the point of each case (its exit status and its one
# located line) is asserted per case all the same.
BATCH = """
import contextlib, io, json, sys
from gaft.cli import main
for argv in json.loads(sys.argv[1]):
    err, out = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        try:
            rc = main(argv)
        except SystemExit as exc:
            rc = exc.code
        except BaseException as exc:  # noqa: BLE001 - reported as a traceback
            rc = 99
            print(f"Traceback (uncaught): {type(exc).__name__}: {exc}", file=err)
    print(json.dumps({"rc": rc, "stderr": err.getvalue(), "stdout": out.getvalue()}))
"""

MINI_FIT = """
trainer: {accelerator: cpu, logger: false, enable_checkpointing: false, enable_progress_bar: false}
model:
  class_path: gaft.modules.stage1.GeoAnchoredAdaptation
  init_args:
    backbone: {name: tiny, img_size: 28}
    adapter: {class_path: gaft.adapters.lora_qkv_mlp.LoRAQKVMLP, init_args: {r: 2}}
    beta_kl: 0.05
    lr: 0.002
    weight_decay: 0.01
    warmup_frac: 0.05
data:
  class_path: gaft.data.forent_datamodule.ForEntDataModule
  init_args: {root: /nonexistent, prior: {class_path: gaft.priors.variants.Proximity}, batch_size: 2,
              val_frac: 0.1, split_seed: 0}
"""


def run_batch(cases: dict[str, list[str]], cwd: Path) -> dict[str, dict]:
    """``{case: {"rc": exit status, "stderr": text}}`` of every case, run in one ``python`` process."""
    import json

    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1", "CUDA_VISIBLE_DEVICES": "",
           "PYTHONWARNINGS": "ignore"}
    done = subprocess.run([sys.executable, "-c", BATCH, json.dumps(list(cases.values()))], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=300)
    lines = [line for line in done.stdout.splitlines() if line.startswith('{"rc"')]
    assert len(lines) == len(cases), done.stdout + done.stderr
    return {name: json.loads(line) for name, line in zip(cases, lines, strict=True)}


def located_line(result: dict, command: str, *where: str, rc: int = 2) -> str:
    """The one ``gaft COMMAND:`` line of a refused case, after checking the exit status and the absence of a
    traceback; every string of ``where`` must be on that line."""
    err = result["stderr"]
    assert result["rc"] == rc, err
    assert "Traceback" not in err and 'File "' not in err and "Given value" not in err, err
    lines = [line for line in err.splitlines() if line.startswith(f"gaft {command}")]
    assert len(lines) == 1, err
    for text in where:
        assert text in lines[0], err
    return lines[0]


FIT_VALUES = {  # --key value → what the one line must name
    "lr negative": (["--model.lr", "-0.002"], "model.lr", "> 0"),
    "lr zero": (["--model.lr", "0"], "model.lr", "> 0"),
    "beta_kl negative": (["--model.beta_kl", "-1"], "model.beta_kl", ">= 0"),
    "LoRA r 0": (["--model.adapter.init_args.r", "0"], "model.adapter.init_args.r", ">= 1"),
    "LoRA r -4": (["--model.adapter.init_args.r", "-4"], "model.adapter.init_args.r", "got -4"),
    "targets typo": (["--model.adapter.init_args.targets", "[attn.qkvv]"], "model.adapter.init_args.targets",
                     "'attn.qkvv'"),
    "alpha_mode unknown": (["--model.adapter.init_args.alpha_mode", "relative"],
                           "model.adapter.init_args.alpha_mode", "'relative'"),
    "batch_size 0": (["--data.batch_size", "0"], "data.batch_size", ">= 1"),
    "val_frac 1.5": (["--data.val_frac", "1.5"], "data.val_frac", "[0, 1)"),
    "val_frac 1.0": (["--data.val_frac", "1.0"], "data.val_frac", "got 1.0"),
    "img_size 100": (["--model.backbone.img_size", "100"], "model.backbone.img_size", "multiple of patch_size"),
    "backbone vit_huge": (["--model.backbone.name", "vit_huge"], "model.backbone", "unknown backbone 'vit_huge'"),
    "lr not a number": (["--model.lr", "abc"], "model.lr", "abc"),
}


def _broken_sets(where: Path) -> None:
    """Hazard sets with one bad line each (Latin-1 text, a 100000×100000 PNG header, a 1×1 image), a
    traversal set with 8-bit depth maps and one of 1×1 frames."""
    import cv2
    from manifest_fixtures import LATIN1, png_header_only
    from rgbd_fixtures import write_set

    from gaft.camera import Camera

    lines = {"latin1": LATIN1 + b",0,\n", "bomb": b"bomb.png,0,\n", "tiny": b"tiny.png,0,\n"}
    for name, line in lines.items():
        root = where / f"hz_{name}"
        root.mkdir()
        for image in ("a.png", "b.png", "c.png"):
            cv2.imwrite(str(root / image), np.zeros((16, 16, 3), np.uint8))
        (root / "bomb.png").write_bytes(png_header_only(100_000, 100_000))
        cv2.imwrite(str(root / "tiny.png"), np.zeros((1, 1, 3), np.uint8))
        (root / "manifest.csv").write_bytes(b"path,label,scenario\na.png,1,log\nb.png,1,rock\nc.png,0,\n" + line)
    small = Camera(fx=50.0, fy=50.0, cx=15.5, cy=11.5, width=32, height=24)
    depth8 = write_set(where / "depth8", [np.ones((24, 32), np.float32)] * 4, small)
    for path in sorted((depth8 / "depth").glob("*.png")):
        cv2.imwrite(str(path), np.full((24, 32), 9, np.uint8))  # an 8-bit visualisation, not depth
    write_set(where / "one", [np.ones((1, 1), np.float32)] * 3, Camera(fx=1.0, fy=1.0, cx=0.0, cy=0.0, width=1,
                                                                            height=1))


def _runs_and_features(where: Path) -> None:
    """Two finished run directories, an unfinished one (its results.csv gone) and a feature file of int64."""
    import shutil

    from report_fixtures import write_run

    write_run(where / "runs", "frozen_rollout", None, base=0.06)
    write_run(where / "runs", "sup_lora_qkv", 0, base=0.01, adapter_params=589_824)
    shutil.copytree(where / "runs" / "frozen_rollout" / "frozen", where / "unfinished")
    (where / "unfinished" / "results.csv").unlink()
    table = synthetic_feature_table({"log": 5, "protrusion": 5}, normals=30, variants=1, dim=4, seed=0)
    save_features(where / "float.npz", table)
    arrays = dict(np.load(where / "float.npz", allow_pickle=False))
    np.savez(where / "int.npz", **{**arrays, "features": arrays["features"].round().astype(np.int64)})


def _adapter_without_json(path: Path) -> None:
    from gaft.adapters import LoRAQKV
    from gaft.adapters.io import json_path, save_adapter
    from gaft.backbone import BackboneConfig

    backbone, adapter = BackboneConfig(name="tiny", img_size=28), LoRAQKV(r=2)
    adapter.inject(backbone.build())
    save_adapter(path, adapter, backbone, training={"global_step": 1})
    json_path(path).unlink()


@pytest.fixture(scope="module")
def batch(tmp_path_factory, tiny):
    """Every case of this file but the entry point's own, run once in one interpreter."""
    where = _write_files(tmp_path_factory.mktemp("batch"))
    (where / "fit.yaml").write_text(MINI_FIT)
    (where / "list.yaml").write_text("- just\n- a list\n")
    (where / "x.adapter.safetensors").write_bytes(b"\x50" + bytes(7) + b'{"__metadata__": {}}' + bytes(60))
    (where / "truncated.ckpt").write_bytes(b"PK\x03\x04\x14\x00" + bytes(200))
    _adapter_without_json(where / "ad.safetensors")
    _broken_sets(where)
    _runs_and_features(where)
    fit = ["fit", "--config", "fit.yaml"]
    cases = {name: [*fit, *argv] for name, (argv, *_) in FIT_VALUES.items()}
    cases["fit: adapter file as --ckpt_path"] = [*fit, "--ckpt_path", "x.adapter.safetensors"]
    cases["fit: truncated checkpoint"] = [*fit, "--ckpt_path", "truncated.ckpt"]
    cases["probe fit: adapter MISSING"] = ["probe", "fit", "--config", str(REPO / "configs/probe/gaft.yaml"),
                                           "--data.root", "/nonexistent", "--model.backbone.name", "tiny",
                                           "--model.adapter", "MISSING", "--model.method", "x", "--model.run", "0",
                                           "--out", "p"]
    cases["test: adapter without its JSON"] = ["test", "--config", str(REPO / "configs/probe/gaft.yaml"),
                                               "--data.root", "/nonexistent", "--model.backbone.name", "tiny",
                                               "--model.adapter", "ad.safetensors", "--model.method", "x"]
    frozen = ["test", "--config", str(REPO / "configs/probe/demo_frozen.yaml"), *TINY]
    for name in ("latin1", "bomb", "tiny"):
        cases[f"test: hazard set with a {name} line"] = [*frozen, "--data.root", f"hz_{name}"]
    cases["data check: non-UTF-8 manifest"] = ["data", "check", "hz_latin1"]
    cases["data check: 8-bit depth"] = ["data", "check", "depth8"]
    cases["prior: 1×1 images"] = ["prior", "--data", "one", "--out", "prior_one"]
    cases["fit: 8-bit depth"] = [*fit, "--data.root", "depth8", "--data.batch_size", "1", "--data.size", "28",
                                 "--data.crop", "32", "--trainer.max_epochs", "1"]
    cases["report: unknown reference"] = ["report", "runs", "--out", "r1", "--reference", "ghost_method",
                                          "--draws", "10"]
    cases["report: unfinished run folder"] = ["report", "runs/frozen_rollout/frozen", "unfinished", "--out", "r2",
                                              "--draws", "10"]
    cases["loso: int64 features"] = ["loso", "--features", "int.npz", "--out", "lo"]
    cases["study: a list"] = ["study", "--config", "list.yaml"]
    cases["loso: a list"] = ["loso", "--config", "list.yaml"]
    cases.update({name: argv for name, (argv, _) in _cases(tiny).items()})
    cases["fit: missing data root, --debug"] = [*cases["fit: missing data root"], "--debug"]
    cases["loso: a fine feature file"] = ["loso", "--features", "float.npz", "--out", "fine", "--protocol.repetitions",
                                          "1", "--protocol.folds", "3", "--protocol.progress", "false",
                                          "--protocol.tensorboard", "false"]
    return run_batch(cases, where)


@pytest.mark.parametrize("case", list(FIT_VALUES))
def test_a_config_value_out_of_range_is_one_located_line(case, batch):
    _, key, reason = FIT_VALUES[case]
    line = located_line(batch[case], "fit", key, reason)
    assert line.count(key) >= 1 and "Namespace(" not in line


def test_ckpt_path_that_is_no_checkpoint_names_its_file(batch):
    located_line(batch["fit: adapter file as --ckpt_path"], "fit", "x.adapter.safetensors",
                 "not a Lightning checkpoint")
    located_line(batch["fit: truncated checkpoint"], "fit", "truncated.ckpt", "not a readable Lightning checkpoint")


def test_a_tool_command_refusal_is_one_line(batch):
    located_line(batch["probe fit: adapter MISSING"], "probe", "MISSING", "does not exist")
    located_line(batch["study: a list"], "study", "list.yaml", "holds a list")
    located_line(batch["loso: a list"], "loso", "list.yaml", "holds a list")


def test_an_adapter_without_its_json_record_is_refused(batch):
    located_line(batch["test: adapter without its JSON"], "test", "ad.json", "--allow_adapter_without_json")


def test_a_bad_manifest_line_or_image_is_one_located_line(batch):
    located_line(batch["test: hazard set with a latin1 line"], "test", "manifest.csv:5", "not UTF-8")
    located_line(batch["test: hazard set with a bomb line"], "test", "manifest.csv:5", "'bomb.png'", "100000")
    located_line(batch["test: hazard set with a tiny line"], "test", "manifest.csv:5", "'tiny.png'", "1×1")
    # gaft data check exits 1 for a set it cannot use (a refused option is 2)
    located_line(batch["data check: non-UTF-8 manifest"], "data", "manifest.csv:5", "not UTF-8", rc=1)


def test_summaries_by_reason_name_the_first_file_and_what_is_wrong(batch):
    check = batch["data check: 8-bit depth"]
    assert check["rc"] != 0 and "Traceback" not in check["stderr"], check
    assert "bad_depth_format: 4 (first: depth file" in check["stdout"] and "frame_0000.png is an 8-bit image" in \
        check["stdout"] and "line 3" in check["stdout"], check["stdout"]
    located_line(batch["prior: 1×1 images"], "prior", "too_small: 3", "frame_0000.png is 1×1 pixels")
    located_line(batch["fit: 8-bit depth"], "fit", "bad_depth_format", "is an 8-bit image", "manifest.csv, line")


def test_a_report_names_what_it_cannot_use_and_loso_refuses_integer_features(batch):
    located_line(batch["report: unknown reference"], "report", "'ghost_method'", "frozen_rollout, sup_lora_qkv")
    located_line(batch["report: unfinished run folder"], "report", "unfinished", "results.csv missing")
    located_line(batch["loso: int64 features"], "loso", "int.npz", "int64")


def test_the_innermost_reason_and_its_key_are_read_from_a_parser_dump():
    """In process: what gaft.errors.config_error reads from jsonargparse's nested messages."""
    from jsonargparse import ArgumentError

    from gaft.errors import config_error

    dump = ('Parser key "model":\n  Does not validate against any of the Union subtypes\n  Subtypes: [A, NoneType]\n'
            "  Errors:\n    - Problem with given class_path 'gaft.modules.stage1.GeoAnchoredAdaptation':\n"
            '        Parser key "lr":\n          Expected a <class \'float\'>. Got value: abc\n'
            "    - Expected a <class 'NoneType'>\n  Given value type: <class 'NestedArg'>\n"
            "  Given value: NestedArg(key='lr', val='abc')")
    assert str(config_error(ArgumentError(None, dump))) == "model.lr: Expected a <class 'float'>. Got value: abc"
    union = ("Does not validate against any of the Union subtypes\nSubtypes: [int, NoneType]\nErrors:\n"
             "  - Expected a <class 'int'>\n  - Expected a <class 'NoneType'>\nGiven value type: <class 'str'>\n"
             "Given value: abc")
    assert str(config_error(ArgumentError(None, f'Parser key "trainer.max_epochs":\n  {union}'))) == \
        "trainer.max_epochs: Expected a <class 'int'>, got abc"
    assert config_error(ValueError("not from a parser")) is None  # only the parser's errors are rewritten
