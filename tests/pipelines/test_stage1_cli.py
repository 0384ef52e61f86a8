import csv
import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml
from stage1_fixtures import counting_export, make_traversal
from synth_fixtures import tiny_dataset

from gaft.backbone import BackboneConfig
from gaft.cli import lightning_cli

REPO = Path(__file__).resolve().parents[2]
CONFIGS = REPO / "configs" / "gaft"
pytestmark = [pytest.mark.filterwarnings("ignore::gaft.backbone.RandomInitWarning"),
              pytest.mark.filterwarnings("ignore::UserWarning"),
              pytest.mark.filterwarnings("ignore::lightning.fabric.utilities.warnings.PossibleUserWarning")]


@pytest.fixture(scope="module")
def traversal(tmp_path_factory):
    return make_traversal(tmp_path_factory.mktemp("trav"), frames=10, sequences=5)


def _printed(capsys, *args) -> dict:
    with pytest.raises(SystemExit) as stop:
        lightning_cli(["fit", *args, "--print_config"])
    assert stop.value.code in (0, None)
    return yaml.safe_load(capsys.readouterr().out)


def test_configs_hold_the_paper_defaults(capsys):
    config = _printed(capsys, "--config", str(CONFIGS / "qkv_mlp.yaml"), "--data.root", "DIR",
                      "--model.backbone.weights", "FILE")
    model, data = config["model"]["init_args"], config["data"]["init_args"]
    assert model["adapter"]["class_path"] == "gaft.adapters.lora_qkv_mlp.LoRAQKVMLP"
    assert model["adapter"]["init_args"] == {"r": 32, "alpha": 0.5, "alpha_mode": "absolute",
                                             "targets": ["attn.qkv", "mlp.fc1", "mlp.fc2"]}
    assert (model["beta_kl"], model["lr"], model["weight_decay"], model["warmup_frac"]) == (0.05, 5e-4, 0.01, 0.05)
    assert model["backbone"]["weights"] == "FILE" and model["backbone"]["name"] == "dinov2_vits14"
    assert (data["root"], data["batch_size"], data["val_frac"]) == ("DIR", 32, 0.05)
    assert data["prior"]["init_args"]["lam"] == 0.3 and config["trainer"]["max_epochs"] == 10
    qkv = _printed(capsys, "--config", str(CONFIGS / "qkv.yaml"), "--data.root", "DIR")
    assert qkv["model"]["init_args"]["adapter"]["init_args"]["targets"] == ["attn.qkv"]
    # an ablation file overrides one value of the adapter and keeps the rest
    demo = _printed(capsys, "--config", str(CONFIGS / "demo.yaml"), "--model.adapter.init_args.r", "2")
    assert demo["model"]["init_args"]["adapter"]["init_args"]["r"] == 2
    assert demo["model"]["init_args"]["backbone"]["name"] == "tiny"


def test_fit_as_in_the_readme(tmp_path_factory, tmp_path):
    synth = tiny_dataset(tmp_path_factory) / "traversal"  # the synthetic forest, 3 sequences of 8 frames
    weights = tmp_path / "tiny.pth"
    torch.save(BackboneConfig(name="tiny").build().state_dict(), weights)
    runs = tmp_path / "runs"
    argv = ["fit", "--config", str(CONFIGS / "qkv_mlp.yaml"), "--data.root", str(synth),
            "--model.backbone.weights", str(weights), "--seed_everything", "3",
            # CPU-test size: a tiny backbone and two steps
            "--model.backbone.name", "tiny", "--model.adapter.init_args.r", "4", "--data.batch_size", "2",
            "--data.num_workers", "0", "--data.val_frac", "0.34", "--trainer.max_epochs", "1",
            "--trainer.limit_train_batches", "2",
            "--trainer.logger.init_args.save_dir", str(runs), "--model.preview_every_n_steps", "1"]
    lightning_cli(argv)
    run = runs / "gaft_qkv_mlp" / "version_0"
    # resuming from a checkpoint file through the CLI: the command-line config rules, the checkpoint restores state
    resumed = lightning_cli([*argv[:-4], "--trainer.max_epochs", "2", "--trainer.logger.init_args.version", "resumed",
                             "--trainer.logger.init_args.save_dir", str(runs),
                             "--ckpt_path", str(run / "checkpoints" / "last.ckpt")])
    assert resumed.trainer.current_epoch == 2 and resumed.trainer.global_step == 4
    for name in ("best.ckpt", "last.ckpt", "best.adapter.safetensors", "best.adapter.json", "last.adapter.json"):
        assert (run / "checkpoints" / name).is_file(), name
    saved = yaml.safe_load((run / "config.yaml").read_text())
    assert saved["seed_everything"] == 3 and saved["trainer"]["precision"] == "32-true"  # fp32 on the CPU
    record = json.loads((run / "checkpoints" / "best.adapter.json").read_text())
    assert record["backbone"]["weights_sha256"] == hashlib.sha256(weights.read_bytes()).hexdigest()
    assert record["adapter"]["name"] == "lora_qkv_mlp" and record["adapter"]["init_args"]["r"] == 4
    assert list(run.glob("events.out.tfevents.*"))


def _losses(metrics: Path) -> list[float]:
    rows = list(csv.DictReader(metrics.open()))
    return [float(r["train/loss_step"]) for r in rows if r.get("train/loss_step")]


def _fit_args(root: Path, runs: Path, name: str) -> list[str]:
    return ["fit", "--config", str(CONFIGS / "demo.yaml"), "--data.root", str(root), "--data.num_workers", "0",
            "--data.batch_size", "2", "--data.val_frac", "0.2", "--data.size", "42", "--model.backbone.img_size", "42",
            "--model.preview_every_n_steps", "0", "--trainer.logger.init_args.save_dir", str(runs),
            "--trainer.logger.init_args.name", name, "--trainer.logger.init_args.version", "v"]


def test_resume_with_other_settings_is_refused_naming_the_keys(traversal, tmp_path, capsys):
    from gaft.cli import main

    runs = tmp_path / "runs"
    args = _fit_args(traversal, runs, "a")
    lightning_cli([*args, "--trainer.max_epochs", "1"])
    last = runs / "a" / "v" / "checkpoints" / "last.ckpt"
    changed = [*args, "--trainer.max_epochs", "2", "--model.lr", "0.01", "--data.split_seed", "4",
               "--ckpt_path", str(last)]
    assert main(changed) == 2
    err = capsys.readouterr().err
    assert "model.init_args.lr: recorded 0.002, requested 0.01" in err and "data.init_args.split_seed" in err
    assert "--allow_changed_settings" in err and "Traceback" not in err
    # the same settings resume; explicitly allowed changes win over the checkpoint's hyperparameters
    allowed = lightning_cli([*changed[:-2], "--allow_changed_settings", "true", "--ckpt_path", str(last)])
    assert allowed.model.lr == 0.01 and allowed.trainer.current_epoch == 2


def test_a_truncated_checkpoint_is_one_message(traversal, tmp_path, capsys):
    from gaft.cli import main

    bad = tmp_path / "last.ckpt"
    bad.write_bytes(b"PK\x03\x04 not a whole checkpoint")
    assert main([*_fit_args(traversal, tmp_path / "runs", "b"), "--ckpt_path", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[0].startswith(f"gaft fit: {bad}: not a readable Lightning checkpoint") and "Traceback" not in str(err)


def test_a_fit_in_which_every_prior_failed_exits_with_the_reasons_and_writes_no_adapter(tmp_path, capsys):
    from gaft.cli import main

    root = make_traversal(tmp_path / "trav", frames=6, sequences=3, failed=tuple(range(6)))
    runs = tmp_path / "runs"
    assert main([*_fit_args(root, runs, "none"), "--trainer.max_epochs", "1"]) == 2
    err = capsys.readouterr().err
    # the reason's first frame is named by its manifest line
    assert "every training frame was left out of L_geo (reasons: no_valid_depth: 4 (first: " in err
    assert "manifest.csv, line " in err
    assert "gaft data check" in err and "Traceback" not in err
    assert not list(runs.rglob("*.adapter.safetensors"))


# multi-node Stage 1: ranks from SLURM's environment, the adapter from global rank 0 ------------------


def _slurm_env(ntasks: int, per_node: int, proc: int, **more: str) -> dict[str, str]:
    """What ``srun`` gives each task of ``--nodes N --ntasks-per-node per_node``."""
    return {"SLURM_NTASKS": str(ntasks), "SLURM_NTASKS_PER_NODE": str(per_node),
            "SLURM_NNODES": str(ntasks // per_node), "SLURM_PROCID": str(proc), "SLURM_LOCALID": str(proc % per_node),
            "SLURM_NODEID": str(proc // per_node),
            "SLURM_JOB_ID": "4242", "SLURM_JOB_NAME": "gaft-fit", **more}


def test_slurm_environment_is_detected_and_gives_the_ranks(monkeypatch):
    from lightning.fabric.plugins.environments import SLURMEnvironment
    from lightning.fabric.utilities.rank_zero import rank_zero_only
    from lightning_utilities.core.rank_zero import rank_zero_only as utils_rank_zero_only

    for key, value in _slurm_env(4, 2, 3, SLURM_NODELIST="node[07-08]").items():
        monkeypatch.setenv(key, value)
    for key in ("MASTER_ADDR", "MASTER_PORT"):  # SLURMEnvironment sets them: undone with the rest
        monkeypatch.setenv(key, "")
        monkeypatch.delenv(key)
    ranks = rank_zero_only.rank, utils_rank_zero_only.rank
    try:
        # the Trainer of `srun gaft fit ... --trainer.num_nodes 2 --trainer.devices 2 --trainer.strategy ddp`,
        # as task 3 builds it (nothing is launched: processes come from srun)
        cli = lightning_cli(["--config", str(CONFIGS / "demo.yaml"), "--data.root", "DIR",
                             "--trainer.num_nodes", "2", "--trainer.devices", "2", "--trainer.strategy", "ddp"],
                            run=False)
        trainer = cli.trainer
        environment = trainer.strategy.cluster_environment
        assert isinstance(environment, SLURMEnvironment) and environment.creates_processes_externally
        assert (trainer.world_size, trainer.global_rank, trainer.local_rank, trainer.node_rank) == (4, 3, 1, 1)
        assert trainer.num_nodes == 2 and not trainer.is_global_zero
        assert (environment.main_address, environment.main_port) == ("node07", 15000 + 4242)
    finally:
        rank_zero_only.rank, utils_rank_zero_only.rank = ranks


_COUNTING_FIT = """
import os, sys
from stage1_fixtures import counting_export
from gaft.modules.stage1 import GeoAnchoredAdaptation

GeoAnchoredAdaptation.export_adapter = counting_export(os.environ["EXPORT_LOG"])
from gaft.cli import main

sys.exit(main(sys.argv[1:]))
"""


def test_two_nodes_through_slurm_ranks_write_the_adapter_once_and_match_one_process(traversal, tmp_path):
    """Two DDP ranks over gloo, started as SLURM starts them: the ranks' losses equal one process on the same
    global batch, and only rank 0 writes adapter files. (Lightning's own ``--trainer.devices 2`` launcher runs
    the same per-rank steps; one two-process fit in the suite tests both.)"""
    import socket

    from safetensors.torch import load_file

    overlay = tmp_path / "overlay.yaml"
    overlay.write_text(yaml.safe_dump({
        "trainer": {"max_steps": 4, "log_every_n_steps": 1, "enable_progress_bar": False,
                    "enable_model_summary": False, "num_sanity_val_steps": 0,
                    "callbacks": [{"class_path": "gaft.modules.callbacks.AdapterCheckpoint",
                                   "init_args": {"monitor": "val/loss", "mode": "min", "save_top_k": 1,
                                                 "save_last": True, "filename": "best"}}],
                    "logger": {"class_path": "lightning.pytorch.loggers.CSVLogger",
                               "init_args": {"save_dir": str(tmp_path / "logs")}}},
        "model": {"init_args": {"preview_every_n_steps": 0}},
        "data": {"init_args": {"root": str(traversal), "num_workers": 0, "val_frac": 0.2}},
    }))
    script = tmp_path / "fit.py"
    script.write_text(_COUNTING_FIT)
    base = [sys.executable, str(script), "fit", "--config", str(CONFIGS / "demo.yaml"), "--config", str(overlay)]
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = str(probe.getsockname()[1])
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), str(REPO / "tests")]), "OMP_NUM_THREADS": "1"}
    # one task per "node", as `srun --nodes 2 --ntasks-per-node 1` starts them: gloo over the loopback
    nodes = [subprocess.Popen([*base, "--data.batch_size", "2", "--trainer.num_nodes", "2", "--trainer.devices", "1",
                               "--trainer.strategy", "ddp", "--trainer.logger.init_args.name", "nodes"],
                              cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                              env={**env, **_slurm_env(2, 1, rank, MASTER_ADDR="127.0.0.1", MASTER_PORT=port),
                                   "EXPORT_LOG": str(tmp_path / "nodes.jsonl")})
             for rank in (0, 1)]
    # the reference, one process of batch 4, runs in this process while the ranks run
    from gaft.cli import main
    from gaft.modules.stage1 import GeoAnchoredAdaptation

    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(tmp_path)
        mp.setattr(sys, "argv", ["gaft"])
        mp.setattr(GeoAnchoredAdaptation, "export_adapter", counting_export(tmp_path / "one.jsonl"))
        assert main([*base[2:], "--data.batch_size", "4", "--trainer.logger.init_args.name", "one"]) == 0
    outputs = [node.communicate(timeout=300)[0] for node in nodes]
    assert [node.returncode for node in nodes] == [0, 0], outputs[0][-3000:] + outputs[1][-3000:]

    exports = {name: [json.loads(line) for line in (tmp_path / f"{name}.jsonl").read_text().splitlines()]
               for name in ("nodes", "one")}
    assert exports["nodes"] and {e["rank"] for e in exports["nodes"]} == {0}  # rank 1 wrote nothing
    assert exports["nodes"] == exports["one"]  # each adapter file once, as one process writes them
    two, single = (tmp_path / "logs" / name / "version_0" / "checkpoints" for name in ("nodes", "one"))
    assert sorted(p.name for p in two.iterdir()) == sorted(p.name for p in single.iterdir())
    got, want = load_file(str(two / "last.adapter.safetensors")), load_file(str(single / "last.adapter.safetensors"))
    assert got.keys() == want.keys()
    for key in want:
        torch.testing.assert_close(got[key], want[key], rtol=1e-3, atol=1e-4)  # Adam amplifies ~1e-7 steps
    # two ranks of batch 2 step on the same global batch as one process of batch 4 (DDP averages the gradients;
    # the sampler gives each rank its half): the same losses within float noise, and it trains
    losses_two, losses_one = _losses(two.parent / "metrics.csv"), _losses(single.parent / "metrics.csv")
    assert len(losses_one) == len(losses_two) == 4 and losses_one[-1] < losses_one[0]
    assert losses_two == pytest.approx(losses_one, rel=1e-4, abs=1e-6)
