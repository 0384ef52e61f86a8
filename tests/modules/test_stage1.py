import copy
import json

import lightning.pytorch as pl
import pytest
import torch
from stage1_fixtures import make_traversal
from torch.utils.data import DataLoader

from gaft.adapters import LoRAQKVMLP
from gaft.adapters.io import AdapterMismatchError, load_adapter
from gaft.backbone import BackboneConfig, VisionTransformer, attention_rollout
from gaft.data.forent_datamodule import ForEntDataModule
from gaft.modules import AdapterCheckpoint, GeoAnchoredAdaptation, NonFiniteLossError, geo_loss
from gaft.priors import Proximity

pytestmark = [pytest.mark.filterwarnings("ignore::gaft.backbone.RandomInitWarning"),
              pytest.mark.filterwarnings("ignore::UserWarning"),
              pytest.mark.filterwarnings("ignore::lightning.fabric.utilities.warnings.PossibleUserWarning")]


@pytest.fixture(scope="module")
def traversal(tmp_path_factory):
    # 10 frames in 5 sequences; val = 1 sequence (2 frames), train = 8 frames; f001 has no valid depth
    return make_traversal(tmp_path_factory.mktemp("trav"), frames=10, sequences=5, failed=(1,))


def _module(seed: int = 0, backbone: BackboneConfig | None = None) -> GeoAnchoredAdaptation:
    pl.seed_everything(seed, verbose=False)
    return GeoAnchoredAdaptation(backbone or BackboneConfig(name="tiny"), LoRAQKVMLP(r=4), beta_kl=0.05, lr=5e-3,
                                 weight_decay=0.01, warmup_frac=0.2)


def _data(root, **kw) -> ForEntDataModule:
    return ForEntDataModule(str(root), Proximity(), batch_size=2, val_frac=0.2, split_seed=0, shuffle_seed=0, **kw)


def _trainer(tmp_path, **kw) -> pl.Trainer:
    defaults = dict(accelerator="cpu", devices=1, logger=False, enable_progress_bar=False,
                    enable_model_summary=False, default_root_dir=tmp_path, num_sanity_val_steps=0)
    return pl.Trainer(**{**defaults, **kw})


def test_losses_at_init_and_one_backbone(traversal):
    module = _module()
    batch = _data(traversal).preview_batch(2)
    losses = module.compute_losses(batch)
    # LoRA starts at the frozen model: KL is 0 and R is the frozen rollout
    assert losses["loss_kl"].abs().item() < 1e-6
    with torch.no_grad():
        out = module.backbone(batch["image"], return_attention=True)
        _, R = attention_rollout(out.attentions, out.num_prefix_tokens, (16, 16), (224, 224))
    expected, _ = geo_loss(R, batch["prior"], batch["valid"] * batch["ok"][:, None, None])
    assert losses["loss_geo"].item() == pytest.approx(expected.item(), rel=1e-5)
    assert losses["loss"].item() == pytest.approx(losses["loss_geo"].item() + 0.05 * losses["loss_kl"].item())
    # the frozen reference is the same module: one ViT, every parameter tensor held once
    assert sum(isinstance(m, VisionTransformer) for m in module.modules()) == 1
    params = list(module.parameters())
    assert len({p.data_ptr() for p in params}) == len(params)
    trainable = {id(p) for p in params if p.requires_grad}
    assert trainable == {id(p) for p in module.adapter.parameters()}


def test_failed_prior_leaves_l_geo_but_not_l_kl(traversal):
    module = _module()
    with torch.no_grad():
        for name, param in module.adapter.named_parameters():
            if "lora_B" in name:
                param.normal_(0.0, 0.5)  # move the adapted model away from the frozen one
    batch = _data(traversal).preview_batch(2)
    assert bool(batch["ok"].all()) and bool(batch["has_image"].all())
    full = module.compute_losses(batch)
    keep = torch.tensor([0.0, 1.0])[:, None, None]  # frame 0's prior failed: W_valid ≡ 0
    failed = {**batch, "ok": torch.tensor([False, True]), "valid": batch["valid"] * keep}
    partial = module.compute_losses(failed)
    assert full["loss_kl"].item() > 1e-6
    assert partial["loss_kl"].item() == pytest.approx(full["loss_kl"].item(), rel=1e-6)  # the image still counts
    expected, _ = geo_loss(full["R"][1:], batch["prior"][1:], batch["valid"][1:])
    assert partial["loss_geo"].item() == pytest.approx(expected.item(), rel=1e-5)  # only frame 1 in L_geo
    unread = {**failed, "has_image": torch.tensor([False, True])}
    one = module.compute_losses(unread)
    assert one["loss_kl"].item() != pytest.approx(full["loss_kl"].item(), rel=1e-6)


def test_training_lowers_geo_loss_and_optimises_only_the_adapter(traversal, tmp_path):
    module = _module()
    frozen = {k: v.clone() for k, v in module.backbone.state_dict().items() if "lora_" not in k}
    batch = _data(traversal).preview_batch(4)
    before = module.compute_losses(batch)["loss_geo"].item()
    trainer = _trainer(tmp_path, max_steps=12, limit_val_batches=0)
    trainer.fit(module, _data(traversal))
    optimizer = trainer.optimizers[0]
    assert {id(p) for g in optimizer.param_groups for p in g["params"]} == {id(p) for p in module.adapter.parameters()}
    assert optimizer.param_groups[0]["weight_decay"] == 0.01
    after = module.compute_losses(batch)["loss_geo"].item()
    assert after < before
    for key, value in module.backbone.state_dict().items():
        if key in frozen:
            assert torch.equal(value, frozen[key]), key
    # frames with a failed prior are counted: f001 is in training, seen once per epoch of 4 batches
    assert trainer.callback_metrics["train/excluded_frames"].item() == 1.0


class _Stop(pl.Callback):
    def __init__(self, step: int) -> None:
        self.step = step

    def on_train_batch_end(self, trainer, *args) -> None:
        if trainer.global_step == self.step:
            trainer.should_stop = True


@pytest.mark.parametrize("stop_at", [3, 4])  # mid-epoch and at the end of epoch 0 (4 batches per epoch)
def test_resume_from_last_ckpt_matches_an_uninterrupted_run(traversal, tmp_path, stop_at):
    def run(directory, callbacks=(), ckpt_path=None):
        module = _module()
        checkpoint = AdapterCheckpoint(dirpath=directory, save_top_k=0, save_last=True, every_n_train_steps=1)
        trainer = _trainer(tmp_path, max_steps=7, callbacks=[checkpoint, *callbacks], deterministic=True)
        trainer.fit(module, _data(traversal), ckpt_path=ckpt_path)
        return module, trainer

    full, _ = run(tmp_path / "full")
    stopped, trainer = run(tmp_path / "part", [_Stop(stop_at)])
    assert trainer.global_step == stop_at
    resumed, trainer = run(tmp_path / "part", ckpt_path=str(tmp_path / "part" / "last.ckpt"))
    assert trainer.global_step == 7
    for key, value in full.adapter.state_dict().items():
        assert torch.equal(value, resumed.adapter.state_dict()[key]), key
    assert not torch.equal(full.adapter.state_dict()[key], stopped.adapter.state_dict()[key])


def test_checkpoints_hold_the_adapter_only_and_export_it(traversal, tmp_path):
    module = _module()
    checkpoint = AdapterCheckpoint(dirpath=tmp_path / "ck", monitor="val/loss", mode="min", save_last=True,
                                   filename="best")
    trainer = _trainer(tmp_path, max_epochs=1, callbacks=[checkpoint])
    trainer.fit(module, _data(traversal))
    saved = torch.load(tmp_path / "ck" / "last.ckpt", weights_only=False)
    assert set(saved["state_dict"]) == {f"backbone.{k}" for k in module.adapter.state_dict()}
    assert saved["gaft"]["backbone"]["weights_sha256"] == BackboneConfig(name="tiny").weights_hash()
    loaded = load_adapter(tmp_path / "ck" / "best.adapter.safetensors", BackboneConfig(name="tiny"),
                          {"name": "lora_qkv_mlp", "init_args": {"r": 4}})
    for key, value in module.adapter.state_dict().items():
        assert torch.equal(loaded.state_dict()[key], value)
    # Lightning's checkpoint contract: the recorded hyperparameters are the init arguments
    restored = GeoAnchoredAdaptation.load_from_checkpoint(tmp_path / "ck" / "last.ckpt", weights_only=False)
    assert restored.beta_kl == 0.05 and restored.lr == 5e-3 and restored.adapter.num_parameters() == \
        module.adapter.num_parameters()
    for key, value in module.adapter.state_dict().items():
        assert torch.equal(restored.adapter.state_dict()[key], value), key
    hparams = {k: v for k, v in saved["hyper_parameters"].items() if k != "_class_path"}
    assert GeoAnchoredAdaptation(**hparams).adapter.num_parameters() == module.adapter.num_parameters()
    assert saved["gaft"]["adapter_parameters"] == module.adapter.num_parameters()  # derived facts live apart
    # the adapter files follow the checkpoints Lightning keeps: a better best replaces its adapter too
    record = json.loads((tmp_path / "ck" / "best.adapter.json").read_text())
    assert record["training"]["checkpoint"] == "best.ckpt" and "val/loss" in record["training"]
    # resuming into another backbone is refused with what differs
    other = _module(backbone=BackboneConfig(name="tiny", seed=9))
    with pytest.raises(AdapterMismatchError, match="weights_sha256"):
        _trainer(tmp_path, max_epochs=2).fit(other, _data(traversal), ckpt_path=str(tmp_path / "ck" / "last.ckpt"))


def test_non_finite_loss_names_the_step_and_frames(traversal, tmp_path):
    dm = _data(traversal)
    dm.setup()
    items = [dm.train_set[i] for i in range(4)]
    poisoned = copy.deepcopy(items)
    poisoned[3]["image"][0, 0, 0] = float("inf")
    loader = DataLoader(items[:2] + poisoned[2:], batch_size=2)
    module = _module()
    names = ", ".join(x["frame_id"] for x in poisoned[2:])
    with pytest.raises(NonFiniteLossError, match=rf"step 1 \(epoch 0, batch 1\).*frames of the batch: {names}"):
        _trainer(tmp_path, max_steps=5).fit(module, loader)


def test_adapter_files_follow_the_checkpoints_lightning_keeps(traversal, tmp_path):
    ck = tmp_path / "ck"
    # no monitor, top 1: Lightning keeps the newest checkpoint only
    checkpoint = AdapterCheckpoint(dirpath=ck, save_top_k=1, filename="ep{epoch}", auto_insert_metric_name=False)
    _trainer(tmp_path, max_epochs=2, callbacks=[checkpoint]).fit(_module(), _data(traversal))
    assert sorted(p.name for p in ck.iterdir()) == ["ep1.adapter.json", "ep1.adapter.safetensors", "ep1.ckpt"]
    # a resumed fit leaves the adapters of checkpoints it does not rewrite as they were
    stamp = (ck / "ep1.adapter.safetensors").stat().st_mtime_ns
    again = AdapterCheckpoint(dirpath=ck, save_top_k=-1, filename="ep{epoch}", auto_insert_metric_name=False)
    _trainer(tmp_path, max_epochs=3, callbacks=[again]).fit(_module(), _data(traversal), ckpt_path=str(ck / "ep1.ckpt"))
    assert (ck / "ep1.adapter.safetensors").stat().st_mtime_ns == stamp
    assert (ck / "ep2.adapter.safetensors").is_file()


def test_one_spec_form_in_hyperparameters_and_adapter_files(tmp_path):
    """The module records the adapter as the adapter files do (its registry name), and a module rebuilt from the
    recorded hyperparameters (what load_from_checkpoint does) has the same adapter."""
    backbone = BackboneConfig(name="tiny", img_size=28)
    module = GeoAnchoredAdaptation(backbone, LoRAQKVMLP(r=2), beta_kl=0.05, lr=1e-3, weight_decay=0.0,
                                   warmup_frac=0.0)
    spec = {"name": "lora_qkv_mlp", "init_args": {"r": 2, "alpha": 0.5, "alpha_mode": "absolute",
                                                  "targets": ["attn.qkv", "mlp.fc1", "mlp.fc2"]}}
    assert module.hparams["adapter"] == spec == module.adapter_spec
    file = module.export_adapter(tmp_path / "a.adapter.safetensors")
    assert json.loads(file.with_suffix(".json").read_text())["adapter"] == spec
    again = GeoAnchoredAdaptation(**{k: v for k, v in module.hparams.items() if k != "_class_path"})
    assert again.adapter.config() == spec and again.adapter.num_parameters() == module.adapter.num_parameters()


def test_an_adapter_spec_by_name_is_accepted_and_a_misspelt_argument_is_not(tmp_path, capsys, monkeypatch):
    """``model.adapter`` takes the class_path form of configs and the name form of the records; a misspelt
    init argument is still refused (it does not slip through as some other mapping)."""
    import sys
    from pathlib import Path

    from gaft.cli import main

    monkeypatch.setattr(sys, "argv", ["gaft"])
    demo = str(Path(__file__).resolve().parents[2] / "configs" / "gaft" / "demo.yaml")
    assert main(["fit", "--config", demo, "--data.root", str(tmp_path), "--model.adapter.init_args.rr", "2",
                 "--print_config"]) == 2
    assert "model.adapter: Option 'rr' is not accepted" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["fit", "--config", demo, "--data.root", str(tmp_path), "--model.adapter",
              '{"name": "lora_qkv", "init_args": {"r": 4}}', "--print_config"])
    assert "name: lora_qkv" in capsys.readouterr().out
