"""Stage 1 ablation files (Table 3): each overrides one value of configs/gaft/qkv.yaml, and that value is what
the instantiated model uses (no silent default)."""

import sys
from pathlib import Path

import pytest
import yaml

from gaft.adapters.lora import LoRALinear
from gaft.cli import lightning_cli
from gaft.priors import PRIORS

REPO = Path(__file__).resolve().parents[2]
BASE = REPO / "configs" / "gaft" / "qkv.yaml"
ABLATIONS = REPO / "configs" / "ablations"
GRID = {
    "beta_kl": ["0.001", "0.005", "0.01", "0.05"],
    "rank": ["8", "16", "32"],
    "prior": ["depth_only", "fixed_plane", "height_band", "proximity"],
    "alpha": ["ratio"],  # gaft's own row: the other reading of the paper's alpha (docs/method.md §14 D7.1)
}
LOGGER_NAME = "trainer.logger.init_args.name"
pytestmark = [pytest.mark.filterwarnings("ignore::gaft.backbone.RandomInitWarning"),
              pytest.mark.filterwarnings("ignore::UserWarning")]


@pytest.fixture(autouse=True)
def _isolated(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "argv", ["gaft"])


def _leaves(tree, prefix=""):
    if isinstance(tree, dict):
        out = {}
        for key, value in tree.items():
            out.update(_leaves(value, f"{prefix}{key}."))
        return out
    return {prefix[:-1]: tree}


def _instantiate(*files: Path):
    configs = [arg for f in files for arg in ("--config", str(f))]
    return lightning_cli([*configs, "--data.root", "TRAVERSAL_DIR", "--model.backbone.name", "tiny"], run=False)


def _files():
    return [(group, setting) for group, settings in GRID.items() for setting in settings]


def test_the_grid_is_complete_and_nothing_else_is_there():
    names = sorted(p.name for p in ABLATIONS.glob("*.yaml"))
    assert names == sorted(f"{g}_{s}.yaml" for g, s in _files())


@pytest.mark.parametrize(("group", "setting"), _files(), ids=lambda v: str(v))
def test_an_ablation_file_overrides_one_value_and_the_model_uses_it(group, setting):
    path = ABLATIONS / f"{group}_{setting}.yaml"
    leaves = _leaves(yaml.safe_load(path.read_text()))
    assert leaves.pop(LOGGER_NAME) == f"gaft_qkv_{group}_{setting}"
    # the Table 3 row, recorded in the adapter files for Stage 2
    assert (leaves.pop("model.init_args.ablation.group"), leaves.pop("model.init_args.ablation.setting")) == \
        (group, setting)
    assert "stacked on configs/gaft/qkv.yaml" in path.read_text()  # the config test stacks it the same way
    cli = _instantiate(BASE, path)
    model, data = cli.model, cli.datamodule
    base = _instantiate(BASE)
    assert model.ablation == {"group": group, "setting": setting} and base.model.ablation is None
    assert cli.trainer.logger.name == f"gaft_qkv_{group}_{setting}"
    if group == "beta_kl":
        assert leaves == {"model.init_args.beta_kl": float(setting)}
        assert model.beta_kl == float(setting)
        assert model.adapter._init_args == base.model.adapter._init_args  # the rest is the base's
        assert data.prior.params() == base.datamodule.prior.params()
    elif group == "rank":
        assert leaves == {"model.init_args.adapter.init_args.r": int(setting)}
        layers = [m for m in model.backbone.modules() if isinstance(m, LoRALinear)]
        assert layers and all(m.lora_A.shape[0] == int(setting) == m.lora_B.shape[1] for m in layers)
        dim = model.backbone.embed_dim
        assert model.adapter.num_parameters() == len(layers) * int(setting) * (dim + 3 * dim)
        assert model.beta_kl == base.model.beta_kl == 0.05
    elif group == "alpha":
        assert leaves == {"model.init_args.adapter.init_args.alpha_mode": "ratio"}
        layers = [m for m in model.backbone.modules() if isinstance(m, LoRALinear)]
        assert model.adapter._init_args["alpha"] == 0.5 and model.adapter._init_args["r"] == 32
        assert layers and all(m.scaling == 0.5 / 32 for m in layers)  # Hu et al.'s alpha / r = 0.015625
        base_layers = [m for m in base.model.backbone.modules() if isinstance(m, LoRALinear)]
        assert all(m.scaling == 0.5 for m in base_layers)  # the default reads alpha as the scale itself
        assert model.beta_kl == 0.05 and data.prior.params() == base.datamodule.prior.params()
    else:
        prefix = "data.init_args.prior."
        assert all(key.startswith(prefix) for key in leaves), sorted(leaves)
        cls = PRIORS.get(setting)
        assert type(data.prior) is cls and leaves[prefix + "class_path"] == f"{cls.__module__}.{cls.__qualname__}"
        given = {k.removeprefix(prefix + "init_args."): v for k, v in leaves.items() if k != prefix + "class_path"}
        effective = data.prior.params()
        assert effective.pop("name") == setting
        # every parameter the prior uses is written in the file, with the value it uses
        assert effective == given
        assert model.beta_kl == 0.05 and model.adapter._init_args["r"] == 32


def test_stage2_records_the_ablation_for_table3(tmp_path, one_thread):
    """``gaft test --config configs/probe/gaft.yaml ... --model.group rank --model.setting 8`` → a Table 3 entry."""
    import json

    from test_supervised import make_shortcut_set

    from gaft.adapters import LoRAQKV
    from gaft.adapters.io import save_adapter
    from gaft.backbone import BackboneConfig
    from gaft.evaluation.runs import load_runs

    root = make_shortcut_set(tmp_path / "hazard", positives=4, normals=12)
    backbone = BackboneConfig(name="tiny", img_size=42)
    adapter = save_adapter(tmp_path / "rank8.safetensors", LoRAQKV(r=8).inject(backbone.build()), backbone)
    out = tmp_path / "probe"
    lightning_cli(["test", "--config", str(REPO / "configs" / "probe" / "gaft.yaml"), "--data.root", str(root),
                   "--data.size", "42", "--data.num_workers", "0", "--data.variants", "2",
                   "--model.backbone.name", "tiny", "--model.backbone.img_size", "42", "--model.adapter", str(adapter),
                   "--model.run", "0", "--model.method", "gaft_qkv", "--model.group", "rank", "--model.setting", "8",
                   "--model.out_dir", str(out), "--model.cache_dir", "null", "--model.protocol.repetitions", "2",
                   "--model.protocol.folds", "3", "--model.protocol.probe.steps", "50",
                   "--model.protocol.tensorboard", "false", "--model.protocol.progress", "false",
                   "--trainer.accelerator", "cpu", "--trainer.enable_progress_bar", "false"])
    summary = json.loads((out / "summary.json").read_text())
    assert (summary["method"], summary["group"], summary["setting"]) == ("gaft_qkv", "rank", "8")
    run = load_runs([out]).runs[0]
    assert run.label == "gaft_qkv[rank=8]" and run.table == "table3"
    from gaft.pipelines.hazard import hazard_evaluation

    with pytest.raises(ValueError, match="model.group and model.setting go together"):
        hazard_evaluation("gaft_qkv", backbone=backbone, group="rank")


def test_stage2_reads_the_ablation_from_the_adapter_file_and_a_flag_overrides(tmp_path):
    """An ablation's adapter records its Table 3 row: gaft test needs no --model.group/--model.setting."""
    from gaft.adapters import LoRAQKV
    from gaft.adapters.io import read_adapter_record
    from gaft.backbone import BackboneConfig
    from gaft.modules.stage1 import GeoAnchoredAdaptation
    from gaft.pipelines.hazard import hazard_evaluation

    backbone = BackboneConfig(name="tiny", img_size=42)
    module = GeoAnchoredAdaptation(backbone, LoRAQKV(r=8), beta_kl=0.05, lr=1e-3, weight_decay=0.0,
                                   warmup_frac=0.0, ablation={"group": "rank", "setting": 8})
    file = module.export_adapter(tmp_path / "best.adapter.safetensors")
    assert read_adapter_record(file)["training"]["ablation"] == {"group": "rank", "setting": "8"}
    read = hazard_evaluation("gaft_qkv", backbone=backbone, adapter=str(file), run=0)
    assert read.evaluation.ablation == {"group": "rank", "setting": "8"}
    flagged = hazard_evaluation("gaft_qkv", backbone=backbone, adapter=str(file), run=0, group="rank",
                                setting="16")
    assert flagged.evaluation.ablation == {"group": "rank", "setting": "16"}
    plain = GeoAnchoredAdaptation(backbone, LoRAQKV(r=8), beta_kl=0.05, lr=1e-3, weight_decay=0.0, warmup_frac=0.0)
    other = plain.export_adapter(tmp_path / "plain.adapter.safetensors")
    assert hazard_evaluation("gaft_qkv", backbone=backbone, adapter=str(other)).evaluation.ablation == {}
    with pytest.raises(ValueError, match="model.ablation must be"):
        GeoAnchoredAdaptation(backbone, LoRAQKV(r=8), beta_kl=0.05, lr=1e-3, weight_decay=0.0, warmup_frac=0.0,
                              ablation={"group": "rank"})
