"""Exact resume of a Stage 1 fit killed with SIGKILL, at an epoch boundary and in the middle of an epoch.

The resumed run must end where an uninterrupted one ends: the same ``global_step`` and the same adapter
weights (bit for bit: the data order, the optimiser and the schedule all resume from the checkpoint).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from stage1_fixtures import make_traversal

HERE = Path(__file__).resolve().parents[1]  # tests/, where the driver lives
DRIVER = HERE / "resume_driver.py"
EPOCHS = 2


@pytest.fixture(scope="module")
def traversal(tmp_path_factory):
    # 10 frames in 5 sequences: 8 training frames, 4 steps per epoch at batch 2
    return make_traversal(tmp_path_factory.mktemp("trav"), frames=10, sequences=5)


@pytest.fixture(scope="module")
def driver(tmp_path_factory):
    """The driver as a fork server: Lightning is imported once, and every fit is a process of its own (forked),
    so that SIGKILL ends it as it would end a user's run."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(HERE.parent), str(HERE)]), "OMP_NUM_THREADS": "1"}
    log = tmp_path_factory.mktemp("driver") / "stderr.txt"
    with log.open("w") as stderr:
        server = subprocess.Popen([sys.executable, str(DRIVER), "--serve"], env=env, stdin=subprocess.PIPE,
                                  stdout=subprocess.PIPE, stderr=stderr, text=True)
        yield server, log
        server.stdin.close()
        server.wait(timeout=60)


def _fit(driver, root: Path, out: Path, kill: str | None = None, ckpt: Path | None = None) -> int:
    """The exit status of one fit run by the driver (-9: killed)."""
    server, log = driver
    server.stdin.write(json.dumps([str(root), str(out), EPOCHS, kill or "", str(ckpt or "")]) + "\n")
    server.stdin.flush()
    answer = server.stdout.readline()
    assert answer, f"the resume driver ended: {log.read_text()[-3000:]}"
    return int(answer)


@pytest.fixture(scope="module")
def uninterrupted(driver, traversal, tmp_path_factory):
    out = tmp_path_factory.mktemp("full")
    assert _fit(driver, traversal, out) == 0
    return torch.load(out / "result.pt")


@pytest.mark.parametrize("kill", ["epoch:1", "step:6"], ids=["end_of_epoch", "mid_epoch"])
def test_a_killed_fit_resumes_exactly(driver, traversal, uninterrupted, tmp_path, kill):
    assert _fit(driver, traversal, tmp_path, kill=kill) == -9  # SIGKILL: nothing after the last checkpoint survives
    assert not (tmp_path / "result.pt").exists()
    assert _fit(driver, traversal, tmp_path, ckpt=tmp_path / "last.ckpt") == 0
    resumed = torch.load(tmp_path / "result.pt")
    assert uninterrupted["global_step"] == 2 * 4 and resumed["global_step"] == uninterrupted["global_step"]
    for key, value in uninterrupted["adapter"].items():
        assert torch.equal(resumed["adapter"][key], value), key


def test_the_data_position_saved_at_an_epoch_end_skips_nothing_of_the_next_epoch(traversal, tmp_path):
    # without validation Lightning checkpoints at the training epoch's end, when trainer.current_epoch already
    # names the next epoch: the saved position must belong to the finished epoch, or a resume skips new batches
    import lightning.pytorch as pl
    from lightning.pytorch.callbacks import ModelCheckpoint

    from gaft.adapters import LoRAQKVMLP
    from gaft.backbone import BackboneConfig
    from gaft.data.forent_datamodule import ForEntDataModule
    from gaft.modules import GeoAnchoredAdaptation
    from gaft.priors import Proximity

    def data():
        return ForEntDataModule(str(traversal), Proximity(), batch_size=2, val_frac=0.0, split_seed=0, shuffle_seed=0)

    module = GeoAnchoredAdaptation(BackboneConfig(name="tiny"), LoRAQKVMLP(r=4), beta_kl=0.05, lr=5e-3,
                                   weight_decay=0.01, warmup_frac=0.2)
    pl.Trainer(accelerator="cpu", max_epochs=1, logger=False, enable_progress_bar=False, enable_model_summary=False,
               callbacks=[ModelCheckpoint(dirpath=tmp_path, save_last=True)]).fit(module, data())
    state = torch.load(tmp_path / "last.ckpt", weights_only=False)["ForEntDataModule"]
    assert state == {"epoch": 0, "batches_done": 5}  # 10 training frames, batch 2
    fresh = data()
    fresh.load_state_dict(state)
    sampler = fresh.train_dataloader().sampler
    sampler.set_epoch(1)  # what Lightning does when the resumed fit starts epoch 1
    assert len(list(sampler)) == 10


def _adapter(path: Path) -> tuple[int, dict]:
    """(recorded global step, tensors) of an adapter file pair."""
    import json

    from safetensors.torch import load_file

    record = json.loads(path.with_suffix(".json").read_text())
    return record["training"]["global_step"], load_file(str(path))


def test_no_adapter_is_older_than_its_checkpoint_after_a_kill_or_a_resume(driver, traversal, uninterrupted,
                                                                         tmp_path):
    final = 2 * 4
    # killed just after the final last.ckpt: its adapter was written before it, in the same save
    assert _fit(driver, traversal, tmp_path, kill=f"saved:{final}") == -9
    step, tensors = _adapter(tmp_path / "last.adapter.safetensors")
    assert step == final
    for key, value in uninterrupted["adapter"].items():
        assert torch.equal(tensors[key], value), key
    # the state an older gaft left (the reproduction): last.ckpt of the final step beside the adapter
    # of step 2; the resumed fit finds training finished and must still rewrite it from last.ckpt's weights
    for suffix in (".safetensors", ".json"):
        (tmp_path / f"stepstep=2.adapter{suffix}").replace(tmp_path / f"last.adapter{suffix}")
    assert _adapter(tmp_path / "last.adapter.safetensors")[0] == 2
    assert _fit(driver, traversal, tmp_path, ckpt=tmp_path / "last.ckpt") == 0
    step, tensors = _adapter(tmp_path / "last.adapter.safetensors")
    assert step == final
    for key, value in uninterrupted["adapter"].items():
        assert torch.equal(tensors[key], value), key  # the same bytes the uninterrupted fit exported
    assert not (tmp_path / "stepstep=2.adapter.safetensors").exists()  # a checkpoint without adapter keeps none
    for checkpoint in tmp_path.glob("*.ckpt"):  # every adapter now names its own checkpoint's step
        adapter = checkpoint.with_name(checkpoint.stem + ".adapter.safetensors")
        if adapter.exists():
            assert _adapter(adapter)[0] == torch.load(checkpoint, weights_only=True)["global_step"], adapter
