"""Stage 1 evidence: corr(R, M*) and L_geo with adapters off and on, L_KL, on the held-out sequences."""

import json
import math

import lightning.pytorch as pl
import numpy as np
import pytest
import torch
from stage1_fixtures import make_traversal

from gaft.adapters import LoRAQKV
from gaft.backbone import BackboneConfig
from gaft.data.forent_datamodule import ForEntDataModule
from gaft.evaluation.stage1_evidence import EVIDENCE_FIGURE, EVIDENCE_FILE, read_evidence
from gaft.modules import AdapterCheckpoint, GeoAnchoredAdaptation
from gaft.modules.evidence import Stage1Evidence, collect_evidence, evidence_of_batch
from gaft.modules.losses import geo_loss, rollout_correlation
from gaft.priors import Proximity

pytestmark = [pytest.mark.filterwarnings("ignore::gaft.backbone.RandomInitWarning"),
              pytest.mark.filterwarnings("ignore::UserWarning"),
              pytest.mark.filterwarnings("ignore::lightning.fabric.utilities.warnings.PossibleUserWarning")]


# the correlation ------------------------------------------------------------------------------------------------


def test_correlation_is_one_where_r_equals_the_prior_and_ignores_invalid_pixels():
    gen = torch.Generator().manual_seed(0)
    prior = torch.rand(3, 8, 8, generator=gen)
    valid = torch.ones(3, 8, 8)
    valid[:, :, :3] = 0
    rollout = prior.clone()
    rollout[:, :, :3] = torch.rand(3, 8, 3, generator=gen)  # anything where W_valid = 0
    r, defined = rollout_correlation(rollout, prior, valid)
    assert defined.all() and torch.allclose(r, torch.ones(3), atol=1e-6)
    assert geo_loss(rollout, prior, valid)[0].item() == 0.0
    r_neg, _ = rollout_correlation(1 - prior, prior, valid)
    assert torch.allclose(r_neg, -torch.ones(3), atol=1e-6)
    # affine in R (the rollout is min-max normalised): still 1
    assert torch.allclose(rollout_correlation(0.3 * prior + 0.1, prior, valid)[0], torch.ones(3), atol=1e-6)


def test_correlation_matches_numpy_on_the_valid_pixels_and_is_undefined_on_constant_maps():
    gen = torch.Generator().manual_seed(1)
    rollout, prior = torch.rand(2, 6, 6, generator=gen), torch.rand(2, 6, 6, generator=gen)
    valid = (torch.rand(2, 6, 6, generator=gen) > 0.3).float()
    r, _ = rollout_correlation(rollout, prior, valid)
    for i in range(2):
        keep = valid[i].bool().numpy()
        expected = np.corrcoef(rollout[i].numpy()[keep], prior[i].numpy()[keep])[0, 1]
        assert r[i].item() == pytest.approx(expected, abs=1e-6)
    flat = torch.zeros(4, 6, 6)
    zero_valid = valid.clone()
    zero_valid[1] = 0
    r, defined = rollout_correlation(torch.cat([rollout, rollout]), torch.cat([prior, flat[:2]]),
                                     torch.cat([zero_valid, valid]))
    # no valid pixel (image 1), or M* constant (a failed prior, images 2 and 3): undefined, not 0
    assert defined.tolist() == [True, False, False, False]
    assert math.isnan(r[1].item()) and math.isnan(r[2].item())


# the evidence of a module -------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def traversal(tmp_path_factory):
    # 10 frames in 5 sequences: validation holds 1 sequence (2 frames); f001 has no valid depth
    return make_traversal(tmp_path_factory.mktemp("trav"), frames=10, sequences=5, failed=(1,))


def _module(seed: int = 0) -> GeoAnchoredAdaptation:
    pl.seed_everything(seed, verbose=False)
    return GeoAnchoredAdaptation(BackboneConfig(name="tiny"), LoRAQKV(r=4), beta_kl=0.05, lr=5e-3, weight_decay=0.01,
                                 warmup_frac=0.2)


def _data(root) -> ForEntDataModule:
    return ForEntDataModule(str(root), Proximity(), batch_size=2, val_frac=0.2, split_seed=0, shuffle_seed=0)


def _perturb(module: GeoAnchoredAdaptation) -> None:
    with torch.no_grad():
        for name, param in module.adapter.named_parameters():
            if "lora_B" in name:
                param.normal_(0.0, 0.5, generator=torch.Generator().manual_seed(3))


def test_planted_adapted_rollout_equal_to_the_prior_gives_correlation_one_and_zero_l_geo(traversal):
    module = _module()
    _perturb(module)  # adapted ≠ frozen
    batch = _data(traversal).preview_batch(4)
    module.eval()
    with torch.no_grad():
        _, adapted = module.rollout(batch["image"], (224, 224))
        with module.adapter.disabled():
            _, frozen = module.rollout(batch["image"], (224, 224))
    planted = {**batch, "prior": adapted.clone(), "valid": torch.ones_like(adapted),
               "ok": torch.ones(len(adapted), dtype=torch.bool)}  # M* := R adapted
    evidence = collect_evidence(module, [planted], figure_frames=2)
    v = {k: np.asarray(x) for k, x in evidence.values.items()}
    np.testing.assert_allclose(v["corr_adapted"], 1.0, atol=1e-5)
    np.testing.assert_allclose(v["loss_geo_adapted"], 0.0, atol=1e-10)
    # frozen values come from the same frames: recomputed here from the frozen rollout of those frames
    expected_r, _ = rollout_correlation(frozen, adapted, torch.ones_like(adapted))
    np.testing.assert_allclose(v["corr_frozen"], expected_r.numpy(), atol=1e-6)
    assert (v["corr_frozen"] < 0.999).all() and (v["loss_geo_frozen"] > 0).all() and (v["loss_kl"] > 0).all()
    assert evidence.frame_ids == list(batch["frame_id"])
    summary = evidence.summary(beta_kl=0.05)
    assert summary["adapted"]["corr"] == pytest.approx(1.0, abs=1e-5) and summary["adapted"]["loss_geo"] < 1e-10
    assert summary["frozen"]["corr"] < summary["adapted"]["corr"]
    assert summary["loss"] == pytest.approx(summary["adapted"]["loss_geo"] + 0.05 * summary["adapted"]["loss_kl"])
    assert [f["frame_id"] for f in evidence.figure] == list(batch["frame_id"][:2])


def test_a_fresh_adapter_is_the_frozen_model_and_failed_priors_leave_geo_and_corr(traversal):
    module = _module()
    dm = _data(traversal)
    batch = dm.preview_batch(2)
    failed = {**batch, "ok": torch.tensor([False, True])}
    result = evidence_of_batch(module, failed)
    assert math.isnan(result["loss_geo_adapted"][0]) and math.isnan(result["corr_adapted"][0])
    assert result["loss_geo_frozen"][1] == result["loss_geo_adapted"][1]  # B = 0: adapters change nothing
    assert result["corr_frozen"][1] == result["corr_adapted"][1]
    assert abs(result["loss_kl"]).max() < 1e-6 and not math.isnan(result["loss_kl"][0])  # the image still counts


def test_the_callback_writes_the_evidence_of_the_best_adapter_beside_the_checkpoints(traversal, tmp_path):
    module = _module()
    dm = _data(traversal)
    checkpoint = AdapterCheckpoint(dirpath=tmp_path / "log" / "checkpoints", monitor="val/loss", mode="min",
                                   save_top_k=1, filename="best")
    trainer = pl.Trainer(accelerator="cpu", devices=1, logger=False, enable_progress_bar=False,
                         enable_model_summary=False, default_root_dir=tmp_path, num_sanity_val_steps=0, max_epochs=2,
                         callbacks=[checkpoint, Stage1Evidence(frames=2)])
    trainer.fit(module, datamodule=dm)
    record = read_evidence(tmp_path / "log")
    assert (tmp_path / "log" / EVIDENCE_FIGURE).stat().st_size > 1000
    assert record["figure"] == EVIDENCE_FIGURE
    val_ids = [dm.val_set.frame_id(i) for i in range(len(dm.val_set))]
    assert record["per_frame"]["frame_id"] == val_ids and record["frames"] == len(val_ids) == 2
    assert record["adapter_weights"] == "best.adapter.safetensors"
    assert record["backbone"]["name"] == "tiny" and record["random_init"] is True
    # the numbers are those of the best adapter, recomputed here
    from gaft.adapters.io import load_adapter

    best = load_adapter(tmp_path / "log" / "checkpoints" / "best.adapter.safetensors", BackboneConfig(name="tiny"))
    module.adapter.load_state_dict(best.state_dict())
    again = collect_evidence(module, dm.val_dataloader()).summary(0.05)
    for section in ("frozen", "adapted"):
        for key in ("loss_geo", "corr"):
            assert record[section][key] == pytest.approx(again[section][key], rel=1e-5)
    assert record["adapted"]["loss_kl"] == pytest.approx(again["adapted"]["loss_kl"], rel=1e-4, abs=1e-9)
    json.dumps(record, allow_nan=False)


def test_a_fit_without_held_out_sequences_says_so(traversal, tmp_path):
    dm = ForEntDataModule(str(traversal), Proximity(), batch_size=2, val_frac=0.0, split_seed=0, shuffle_seed=0)
    trainer = pl.Trainer(accelerator="cpu", devices=1, logger=False, enable_progress_bar=False,
                         enable_model_summary=False, default_root_dir=tmp_path, max_epochs=1, limit_train_batches=1,
                         enable_checkpointing=False, callbacks=[Stage1Evidence()])
    trainer.fit(_module(), datamodule=dm)
    record = json.loads((tmp_path / EVIDENCE_FILE).read_text())
    assert record["frames"] == 0 and record["split"].startswith("none") and record["adapted"]["corr"] is None
    assert record["figure"] is None and not (tmp_path / EVIDENCE_FIGURE).exists()
