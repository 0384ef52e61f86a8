"""No config can rot: every YAML under ``configs/`` is parsed and instantiated with the tiny backbone.

How a file is run is read from the file itself:

- a file whose header says ``stacked on configs/<base>.yaml`` is an override file: it is instantiated
  stacked on that base (``--config BASE --config FILE``), as its header tells people to run it;
- a top-level ``model.class_path`` makes it a LightningCLI config (the subcommand follows from the class,
  :data:`SUBCOMMANDS`); top-level ``method`` + ``adapter`` make it a ``gaft supervised`` config.

``configs/study/`` holds study descriptions of another command and is left to its own tests.
"""

import re
import sys
from pathlib import Path

import pytest
import yaml
from synth_fixtures import tiny_dataset

from gaft.adapters import LoRAQKV
from gaft.adapters.io import save_adapter
from gaft.backbone import BackboneConfig
from gaft.cli import lightning_cli
from gaft.pipelines.supervised import instantiate

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "configs"
SKIPPED = ("study",)
SUBCOMMANDS = {
    "gaft.modules.stage1.GeoAnchoredAdaptation": "fit",
    "gaft.pipelines.hazard.hazard_evaluation": "test",  # builds a gaft.modules.extractor.HazardFeatureExtractor
    "gaft.modules.extractor.HazardFeatureExtractor": "test",
}
STACKED = re.compile(r"stacked on (configs/[\w./-]+\.yaml)")
pytestmark = [pytest.mark.filterwarnings("ignore::gaft.backbone.RandomInitWarning"),
              pytest.mark.filterwarnings("ignore::UserWarning"),
              pytest.mark.filterwarnings("ignore::lightning.fabric.utilities.warnings.PossibleUserWarning")]


def config_files() -> list[Path]:
    return sorted(p for p in CONFIGS.rglob("*.yaml") if p.relative_to(CONFIGS).parts[0] not in SKIPPED)


def base_of(path: Path) -> Path | None:
    """The base config an override file is stacked on (from its header comment), or None."""
    header = "".join(line for line in path.read_text().splitlines(keepends=True) if line.startswith("#"))
    found = STACKED.search(header)
    return REPO / found.group(1) if found else None


def stack_of(path: Path) -> list[Path]:
    """Base first, then the files stacked on it, ending with ``path``."""
    chain = [path]
    while (base := base_of(chain[0])) is not None:
        assert base.is_file(), f"{chain[0]}: stacked on {base}, which does not exist"
        assert base not in chain, f"{path}: circular stacking"
        chain.insert(0, base)
    return chain


def kind_of(chain: list[Path]) -> str:
    merged = yaml.safe_load(chain[0].read_text()) or {}  # the stand-alone base says what runs it
    model = merged.get("model")
    if isinstance(model, dict) and "class_path" in model:
        assert model["class_path"] in SUBCOMMANDS, (
            f"{chain[-1]}: model {model['class_path']} has no subcommand in tests/test_configs.py SUBCOMMANDS; add it")
        return SUBCOMMANDS[model["class_path"]]
    if {"method", "adapter", "data"} <= set(merged):
        return "supervised"
    if {"objective", "backbone", "data"} <= set(merged):
        return "pretrain"
    raise AssertionError(f"{chain[-1]}: neither a LightningCLI config (model.class_path) nor a gaft supervised "
                         "config (method, adapter, data); teach tests/test_configs.py how to run it")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return tiny_dataset(tmp_path_factory)


@pytest.fixture(scope="module")
def tiny_adapter(tmp_path_factory):
    """An adapter file of the tiny backbone, for configs that require one."""
    backbone = BackboneConfig(name="tiny")
    adapter = LoRAQKV(r=2).inject(backbone.build())
    return save_adapter(tmp_path_factory.mktemp("adapter") / "tiny.safetensors", adapter, backbone)


@pytest.fixture(autouse=True)
def _isolated(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # relative output folders of the configs land here
    monkeypatch.setattr(sys, "argv", ["gaft"])


def _lightning(chain: list[Path], kind: str, tiny: Path, adapter: Path):
    configs = [arg for file in chain for arg in ("--config", str(file))]
    root = tiny / ("traversal" if kind == "fit" else "hazard")
    extra = ["--data.root", str(root), "--model.backbone.name", "tiny"]
    merged: dict = {}
    for file in chain:
        merged.update((yaml.safe_load(file.read_text()) or {}).get("model", {}).get("init_args", {}))
    if merged.get("require_adapter"):
        extra += ["--model.adapter", str(adapter), "--model.run", "0"]
    if "method" not in merged and kind != "fit":
        extra += ["--model.method", "gaft_test"]
    cli = lightning_cli([*configs, *extra], run=False)
    assert cli.model.backbone.embed_dim == 32  # the tiny override took
    assert Path(cli.datamodule.root) == root and cli.trainer is not None
    return cli


@pytest.mark.parametrize("path", config_files(), ids=lambda p: str(p.relative_to(CONFIGS)))
def test_every_config_instantiates_with_the_tiny_backbone(path, tiny, tiny_adapter):
    chain = stack_of(path)
    kind = kind_of(chain)
    if kind == "pretrain":  # gaft pretrain: its parser, and the module built from what it parsed
        import inspect

        from gaft.commands import build_parser, discover
        from gaft.modules.pretrain import BackbonePretraining

        configs = [arg for file in chain for arg in ("--config", str(file))]
        parser = build_parser("pretrain", discover()["pretrain"])
        cfg = parser.instantiate_classes(parser.parse_args([*configs, "--backbone.name", "tiny",
                                                            "--data.root", str(tiny / "traversal")]))
        names = [n for n in inspect.signature(BackbonePretraining).parameters if n != "self"]
        assert BackbonePretraining(**{n: cfg[n] for n in names}).backbone.embed_dim == 32
        assert cfg.data.root == str(tiny / "traversal") and cfg.data.size == cfg.backbone.img_size
    elif kind == "supervised":
        configs = [arg for file in chain for arg in ("--config", str(file))]
        baseline = instantiate([*configs, "--data.root", str(tiny / "hazard"), "--backbone.name", "tiny",
                                "--backbone.weights", "null"])
        assert baseline.backbone.name == "tiny" and baseline.adapter_params > 0
        assert baseline.data.root == str(tiny / "hazard")
    else:
        cli = _lightning(chain, kind, tiny, tiny_adapter)
        assert type(cli.model).__module__ + "." + type(cli.model).__name__ in SUBCOMMANDS


def test_config_folders_are_known():
    folders = {p.relative_to(CONFIGS).parts[0] for p in CONFIGS.rglob("*.yaml")}
    assert {"gaft", "probe", "baselines", "ablations"} <= folders
    assert len(config_files()) >= 25


# the frozen pooling controls ---------------------------------------------------------------------


def _printed(capsys, config: Path) -> dict:
    with pytest.raises(SystemExit) as stop:
        lightning_cli(["test", "--config", str(config), "--data.root", "DIR", "--print_config"])
    assert stop.value.code in (0, None)
    return yaml.safe_load(capsys.readouterr().out)


@pytest.mark.parametrize("pooling", ["cls", "mean"])
def test_frozen_controls_differ_from_rollout_only_by_pooling_method_and_folders(capsys, pooling):
    rollout = _printed(capsys, CONFIGS / "probe" / "frozen_rollout.yaml")
    control = _printed(capsys, CONFIGS / "probe" / f"frozen_{pooling}.yaml")
    name = f"frozen_{pooling}"
    model = control["model"]["init_args"]
    assert model["pooling"][0] == pooling
    assert sorted(model["pooling"]) == sorted(rollout["model"]["init_args"]["pooling"])  # one cached forward
    assert model["method"] == name and model["out_dir"] == f"runs/probe/{name}"
    assert model["cache_dir"] == "{out_dir}/cache"  # nothing is written outside the output folder by default
    for config in (rollout, control):
        for key in ("pooling", "method", "out_dir"):
            config["model"]["init_args"].pop(key)
    assert control == rollout


def test_a_frozen_control_runs_alone(tmp_path, tiny, one_thread):
    """``gaft test --config configs/probe/frozen_cls.yaml`` on the tiny set: CLS features, summary of frozen_cls."""
    import json

    lightning_cli(["test", "--config", str(CONFIGS / "probe" / "frozen_cls.yaml"), "--data.root", str(tiny / "hazard"),
                   "--data.size", "42", "--data.num_workers", "0", "--data.variants", "2",
                   "--model.backbone.name", "tiny", "--model.backbone.img_size", "42",
                   "--model.protocol.repetitions", "2", "--model.protocol.folds", "3", "--model.protocol.chunk", "2",
                   "--model.protocol.probe.steps", "50", "--model.protocol.tensorboard", "false",
                   "--model.protocol.progress", "false", "--model.cache_dir", "null",
                   "--trainer.accelerator", "cpu", "--trainer.enable_progress_bar", "false"])
    out = tmp_path / "runs" / "probe" / "frozen_cls"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["method"] == "frozen_cls" and summary["pooling"] == "cls"
    assert (out / "config.yaml").is_file()  # the run's config lands in its own output folder
    assert sorted(p.name for p in tmp_path.iterdir()) == ["runs"] and sorted(
        p.name for p in (tmp_path / "runs").iterdir()) == ["probe"]  # and nothing else is written
    assert "group" not in summary  # the report files frozen_cls under Table 3's pooling rows by its name


# every open choice of the prior is visible --------------------------------------------------------


@pytest.mark.parametrize("path", sorted((CONFIGS / "gaft").glob("*.yaml")), ids=lambda p: p.name)
def test_stage1_configs_write_every_prior_parameter_with_the_value_used(path):
    """The RANSAC gates gaft adds (score_points, max_tilt_deg, min_camera_height) are config values, not defaults."""
    from gaft.priors.variants import Proximity

    prior = (yaml.safe_load(path.read_text()).get("data") or {}).get("init_args", {}).get("prior")
    if prior is None:
        assert base_of(path) is not None, f"{path}: a stand-alone Stage 1 config without data.prior"
        return  # a file stacked on a base inherits the base's prior
    assert prior["class_path"] == "gaft.priors.variants.Proximity"
    written = prior["init_args"]
    used = Proximity(**written).params()
    assert used.pop("name") == "proximity"
    assert written == used  # every parameter, and nothing else
    assert {"score_points", "max_tilt_deg", "min_camera_height"} <= set(written)
