"""The guard of the science, small and fast: with a tiny pretrained stand-in, the chain the method rests on holds.

1. Pretraining on geometry learns it: on held-out frames the geometry loss (inverse depth, normal, height
   above the ground plane) falls well below its value at initialisation.
2. GAFT's Stage 1 moves the rollout onto M*: the correlation of R with M* (the Stage 1 evidence's measure)
   rises well above the frozen stand-in's.
3. Rollout pooling carries that map into the Stage 2 feature: the weights the extraction's pooling gives
   the patch tokens follow the rollout (read through the extraction's own functions).

Each check is an ordering with a margin, not a float to match, so it holds on any CPU and thread count
(docs/method.md §15). Each break a bug could bring — the geometry loss not reaching the backbone, a
rollout that carries no gradient or no attention, rollout pooling replaced by mean pooling — is applied
by monkeypatching and must make its check fail: ``intact`` passes every check, each break fails its own.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from pretrain_fixtures import pretrain_corpus
from synth_fixtures import tiny_dataset
from torch.utils.data import default_collate

import gaft.modules.extractor as extractor
import gaft.modules.pretrain as pretrain_module
import gaft.modules.stage1 as stage1_module
from gaft.backbone import BackboneConfig, RandomInitWarning, attention_rollout
from gaft.heads.pooling import pool_features

SIZE, PRESET, PATCH = 56, "compact_xs14", 14  # 4x4 patches: tiny and fast, still a grid the rollout can move on
PRETRAIN_STEPS, STAGE1_STEPS = 50, 40
# margins, each well inside what the intact chain shows on this data (a loss ratio near 0.3, a gain near 0.2)
LOSS_RATIO = 0.6  # held-out geometry loss after pretraining over the loss at initialisation, at most
CORRELATION_GAIN = 0.1  # GAFT's R–M* correlation over the frozen stand-in's, at least


@pytest.fixture(scope="module")
def corpus(tmp_path_factory, one_thread):
    from gaft.data.pretrain_datamodule import PretrainDataModule

    dm = PretrainDataModule(str(pretrain_corpus(tmp_path_factory)), batch_size=8, size=SIZE, patch=PATCH,
                            val_frac=0.34, num_workers=0)
    dm.setup()
    return dm


@pytest.fixture(scope="module")
def traversal(tmp_path_factory, one_thread):
    """The benchmark's tiny traversal set with M* at SIZE, read once: (train items, held-out items)."""
    from gaft.data.forent_datamodule import ForEntDataModule
    from gaft.priors.variants import Proximity

    dm = ForEntDataModule(str(tiny_dataset(tmp_path_factory) / "traversal"), Proximity(), batch_size=8,
                          val_frac=0.34, split_seed=0, size=SIZE)
    dm.setup()
    return [dm.train_set[i] for i in range(len(dm.train_set))], [dm.val_set[i] for i in range(len(dm.val_set))]


def pretrained(dm, steps: int = PRETRAIN_STEPS):
    """The stand-in trained by the module's own losses and augmentation (a plain loop: no Trainer to start)."""
    torch.manual_seed(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RandomInitWarning)
        model = pretrain_module.BackbonePretraining(BackboneConfig(PRESET, img_size=SIZE), lr=3e-3, jitter=0.2)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3, weight_decay=0.05)
    data = dm.train_set
    order = np.random.default_rng(0)
    for step in range(steps):
        idx = torch.from_numpy(order.choice(len(data), size=8, replace=len(data) < 8))
        g = torch.Generator().manual_seed(step)
        x, t, m = pretrain_module.augment(data.images[idx], data.targets[idx], data.masks[idx], g, True, 0.2)
        loss = model.losses(x, t, m)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    return model.eval()


def geometry_val_loss(model, dm) -> float:
    """The geometry loss of ``model`` (backbone and head) on the held-out frames, unaugmented."""
    data = dm.val_set
    with torch.no_grad():
        return float(model.losses(data.images.permute(0, 3, 1, 2).float() / 255.0, data.targets,
                                  data.masks)["geometry"])


def gaft_adapter(weights, items, tmp_path):
    """Stage 1 (the module's own losses, rollout included) for a few steps; the adapter file it exports."""
    from gaft.adapters.lora_qkv_mlp import LoRAQKVMLP

    torch.manual_seed(0)
    module = stage1_module.GeoAnchoredAdaptation(
        BackboneConfig(PRESET, weights=str(weights), img_size=SIZE),
        LoRAQKVMLP(r=8, alpha=0.5, alpha_mode="absolute", targets=["attn.qkv", "mlp.fc1", "mlp.fc2"]),
        beta_kl=0.05, lr=5e-3, weight_decay=0.01, warmup_frac=0.0)
    opt = torch.optim.AdamW(module.adapter.parameters(), lr=5e-3, weight_decay=0.01)
    order = np.random.default_rng(0)
    for _ in range(STAGE1_STEPS):
        batch = default_collate([items[i] for i in order.choice(len(items), size=8, replace=False)])
        loss = module.compute_losses(batch)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    return module.export_adapter(tmp_path / "adapter.safetensors")


def pooling_weights(weights, adapter, items) -> float:
    """How closely the weights of the extraction's rollout pooling follow the rollout: their correlation with a.

    The weights are read through the extraction's own pooling: pooling the identity (patch p's "feature" is
    the p-th unit vector) returns them, [B, P]; rollout pooling gives a / Σa (correlation 1), mean pooling
    uniform weights (NaN: no correlation is defined). The same pooling of the real tokens must be the
    extractor's rollout feature, so these are the weights of the feature Stage 2 uses.
    """
    model = extractor.PooledFeatures(BackboneConfig(PRESET, weights=str(weights), img_size=SIZE), adapter=adapter)
    images = default_collate(items)["image"]
    with torch.no_grad():
        out = model.backbone(images, return_attention=True)
        a, _ = extractor.attention_rollout(out.attentions, out.num_prefix_tokens, model.backbone.grid_size,
                                           out_size=None)
        expected = extractor.pool_features(out.cls, out.patches, a, "rollout")
        torch.testing.assert_close(model(images)["rollout"], expected, rtol=1e-4, atol=1e-5)  # another call
        B, P = a.shape
        w = extractor.pool_features(torch.zeros(B, P), torch.eye(P).expand(B, P, P), a, "rollout")  # [B, P]
    r = [float(torch.corrcoef(torch.stack([w[b], a[b]]).double())[0, 1]) for b in range(B)
         if w[b].std() > 1e-9 and a[b].std() > 1e-9]
    return float(np.mean(r)) if r else float("nan")


def rollout_correlation(weights, adapter, items) -> float:
    """Mean Pearson correlation of R and M* over the valid pixels of ``items`` (the Stage 1 evidence's measure)."""
    from gaft.modules.losses import rollout_correlation as correlation

    model = extractor.PooledFeatures(BackboneConfig(PRESET, weights=str(weights), img_size=SIZE), adapter=adapter)
    batch = default_collate(items)
    with torch.no_grad():
        out = model.backbone(batch["image"], return_attention=True)
        _, R = extractor.attention_rollout(out.attentions, out.num_prefix_tokens, model.backbone.grid_size,
                                           out_size=(SIZE, SIZE))
    r, defined = correlation(R, batch["prior"], batch["valid"])
    return float(r[defined].mean()) if bool(defined.any()) else float("nan")


@pytest.fixture(scope="module")
def standin(corpus, tmp_path_factory):
    """The intact stand-in (pretrained once for the module) and its weights file."""
    from safetensors.torch import save_file

    model = pretrained(corpus)
    path = tmp_path_factory.mktemp("standin") / "backbone.safetensors"
    save_file(model.backbone_state(), str(path))
    return model, path


@pytest.fixture(scope="module")
def intact_adapter(standin, traversal, tmp_path_factory):
    """Stage 1 of the intact chain, shared by the checks whose break acts after it."""
    return gaft_adapter(standin[1], traversal[0], tmp_path_factory.mktemp("gaft"))


def _uniform_rollout(attentions, num_prefix_tokens, grid, out_size=None, eps=1e-8):
    a, R = attention_rollout(attentions, num_prefix_tokens, grid, out_size=out_size, eps=eps)
    return torch.ones_like(a) + 0 * a, torch.full_like(R, 0.5) + 0 * R


def _detached_rollout(attentions, *args, **kwargs):
    return attention_rollout([x.detach() for x in attentions], *args, **kwargs)


def _mean_pooling(cls, patches, rollout_weights=None, mode="rollout", eps=1e-12):
    return pool_features(cls, patches, rollout_weights, "mean" if mode == "rollout" else mode, eps)


BREAKS = {
    "intact": {},
    "geometry_loss": {(pretrain_module, "geometry_loss"):
                      lambda pred, target, masks: {k: (pred * 0).sum() for k in ("depth", "normal", "height",
                                                                                  "geometry")}},
    "rollout_no_gradient": {(stage1_module, "attention_rollout"): _detached_rollout},
    "rollout_uniform": {(stage1_module, "attention_rollout"): _uniform_rollout,
                        (extractor, "attention_rollout"): _uniform_rollout},
    "mean_pooling": {(extractor, "pool_features"): _mean_pooling},
}
FAILS = {"geometry_loss": "geometry", "rollout_no_gradient": "gaft_over_frozen",
         "rollout_uniform": "gaft_over_frozen", "mean_pooling": "rollout_pooling"}


@pytest.mark.parametrize("broken", list(BREAKS))
def test_science_holds_intact_and_each_break_fails_it(broken, corpus, traversal, standin, intact_adapter, tmp_path,
                                                      monkeypatch):
    for (module, name), replacement in BREAKS[broken].items():
        monkeypatch.setattr(module, name, replacement)
    train, held_out = traversal
    checks, values = {}, {}
    if broken in ("intact", "geometry_loss"):
        model = pretrained(corpus) if broken == "geometry_loss" else standin[0]
        loss, initial = geometry_val_loss(model, corpus), geometry_val_loss(pretrained(corpus, steps=0), corpus)
        checks["geometry"] = loss < LOSS_RATIO * initial
        values.update(loss=round(loss, 3), initial=round(initial, 3))
    if broken != "geometry_loss":
        weights = standin[1]
        # the rollout's breaks act in Stage 1 too; the pooling's only in the extraction
        adapter = gaft_adapter(weights, train, tmp_path) if broken.startswith("rollout") else intact_adapter
        frames = train + held_out  # the guard is about the chain, not about generalising from 16 frames
        r_gaft, r_frozen = rollout_correlation(weights, adapter, frames), rollout_correlation(weights, None, frames)
        checks["gaft_over_frozen"] = r_gaft > r_frozen + CORRELATION_GAIN  # NaN (a constant R) fails
        follows = pooling_weights(weights, adapter, frames)
        checks["rollout_pooling"] = follows > 0.99  # NaN (uniform weights) fails
        values.update(r_gaft=round(r_gaft, 3), r_frozen=round(r_frozen, 3), pooling_follows_rollout=round(follows, 4))
    if broken == "intact":
        assert all(checks.values()), (checks, values)
    else:
        assert not checks[FAILS[broken]], f"{broken}: the break went unnoticed: {checks} {values}"
