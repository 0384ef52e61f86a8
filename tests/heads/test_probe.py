import math

import numpy as np
import pytest
import torch

from gaft.heads import (
    AffineProbe,
    ProbeConfig,
    fit_probe,
    fit_probes,
    fit_probes_sequential,
    focal_loss,
    focal_loss_grad,
    pool_features,
)

pytestmark = pytest.mark.usefixtures("one_thread")


def test_focal_loss_known_value_and_alpha():
    z = torch.zeros(2, dtype=torch.float64)
    y = torch.tensor([1, 0])
    loss = focal_loss(z, y, alpha=0.75, gamma=2.0, reduction="none")
    # p_t = 0.5: -α_t · 0.25 · log 0.5
    assert loss[0].item() == pytest.approx(0.75 * 0.25 * math.log(2))
    assert loss[1].item() == pytest.approx(0.25 * 0.25 * math.log(2))
    assert focal_loss(z, y).item() == pytest.approx(0.5 * 0.25 * math.log(2))


def test_focal_loss_is_stable_and_its_closed_form_gradient_matches_autograd():
    z = torch.tensor([-200.0, -20.0, -1.0, 0.0, 0.5, 30.0, 200.0], dtype=torch.float64, requires_grad=True)
    y = torch.tensor([1, 0, 1, 0, 1, 1, 0])
    per = focal_loss(z, y, reduction="none")
    assert torch.isfinite(per).all()
    assert per[0].item() == pytest.approx(0.75 * 200.0)  # confidently wrong positive: ≈ α·|z|
    per.sum().backward()
    assert torch.allclose(z.grad, focal_loss_grad(z.detach(), y), atol=1e-12)


def test_focal_loss_weighted_mean_is_the_mean_over_masked_samples():
    g = torch.Generator().manual_seed(0)
    z, y = torch.randn(50, generator=g), (torch.rand(50, generator=g) < 0.3).long()
    mask = torch.rand(50, generator=g) < 0.5
    assert focal_loss(z, y, weight=mask).item() == pytest.approx(focal_loss(z[mask], y[mask]).item(), rel=1e-6)


def test_pooling_modes():
    cls = torch.tensor([[9.0, 9.0]])
    patches = torch.tensor([[[1.0, 0.0], [0.0, 1.0], [2.0, 2.0]]])  # [1, 3, 2]
    a = torch.tensor([[1.0, 3.0, 0.0]])  # raw weights, normalised to 1/4, 3/4, 0
    assert torch.allclose(pool_features(cls, patches, a, "rollout"), torch.tensor([[0.25, 0.75]]))
    assert torch.allclose(pool_features(cls, patches, None, "mean"), torch.tensor([[1.0, 1.0]]))
    assert torch.equal(pool_features(cls, patches, None, "cls"), cls)
    with pytest.raises(ValueError, match="rollout_weights"):
        pool_features(cls, patches, None, "rollout")
    with pytest.raises(ValueError, match="unknown pooling"):
        pool_features(cls, patches, a, "max")


def _problem(seed=0, n=160, d=12):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, d)) * rng.uniform(0.5, 4, d) + rng.normal(size=d) * 10  # uneven scales, offsets
    y = rng.random(n) < 0.2
    X[y, :3] += 1.5
    mask = rng.random((7, n)) < 0.7
    return X, y, mask


@pytest.mark.parametrize("dtype,atol", [("float64", 1e-9), ("float32", 2e-3)])  # float32: Adam amplifies rounding
def test_batched_probes_match_the_sequential_oracle(dtype, atol):
    X, y, mask = _problem()
    cfg = ProbeConfig(steps=60, weight_decay=0.01, dtype=dtype)
    batch = fit_probes(X, y, mask, cfg, groups=[0, 1, 0, 2, 1, 0, 2])
    oracle = fit_probes_sequential(X, y, mask, cfg)
    for name in ("mean", "std", "weight", "bias"):
        assert torch.allclose(getattr(batch, name), getattr(oracle, name), atol=atol, rtol=atol), name
    assert torch.allclose(batch.scores(X), oracle.scores(X), atol=10 * atol, rtol=atol)
    # a probe never sees rows outside its mask: changing them changes nothing
    X2 = X.copy()
    X2[~mask[0]] += 100.0
    moved = fit_probes(X2, y, mask[:1], cfg)
    assert torch.allclose(moved.weight, batch.weight[:1], atol=atol, rtol=atol)


def test_fit_probe_zero_init_standardisation_and_constant_features():
    X, y, _ = _problem(1)
    X[:, 5] = 3.0  # constant: the clamped std must keep everything finite
    probe = fit_probe(X, y, ProbeConfig(steps=0))
    assert torch.equal(probe.weight, torch.zeros(X.shape[1], dtype=torch.float32))
    assert probe.std[5].item() == pytest.approx(1e-6)
    trained = fit_probes(X, y, np.ones((1, len(y)), bool), ProbeConfig(steps=50))
    assert torch.isfinite(trained.scores(X)).all()
    assert torch.allclose(trained.mean[0], torch.as_tensor(X.mean(0), dtype=torch.float32), atol=1e-4)
    scores = trained.scores(X)[0].numpy()
    assert scores[y].mean() > scores[~y].mean() + 0.5  # it learned the planted direction


def test_fit_probes_rejects_bad_masks():
    X, y, mask = _problem()
    mask[2] = False
    with pytest.raises(ValueError, match=r"rows \[2\] select no training rows"):
        fit_probes(X, y, mask)
    with pytest.raises(ValueError, match="train_mask must be"):
        fit_probes(X, y, mask[:, :10])


def test_affine_probe_matches_the_fitted_probe():
    X, y, _ = _problem(2)
    head = AffineProbe(dim=X.shape[1], config={"steps": 20})
    assert torch.equal(head(torch.zeros(3, X.shape[1])), torch.zeros(3))  # zero init
    probe = fit_probe(X, y, ProbeConfig(steps=20))
    head.fit(X, y)
    Xt = torch.as_tensor(X, dtype=torch.float32)
    assert torch.allclose(head(Xt), probe.scores(X), atol=1e-5)
