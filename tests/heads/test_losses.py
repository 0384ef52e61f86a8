import math

import pytest
import torch

from gaft.modules.losses import geo_loss, kl_loss, warmup_cosine


def test_geo_loss_masked_mean_per_image_then_over_images_with_weight():
    R = torch.zeros(3, 2, 2)
    M = torch.zeros(3, 2, 2)
    W = torch.zeros(3, 2, 2)
    # image 0: two valid pixels with errors 0.5 and 0.1 -> (0.25 + 0.01) / 2 = 0.13
    R[0, 0, 0], R[0, 1, 1] = 0.5, 0.1
    W[0, 0, 0] = W[0, 1, 1] = 1
    R[0, 0, 1] = 9.0  # a large error outside W_valid must not count
    # image 1: no valid pixel -> left out of the mean (not counted as 0)
    R[1] = 1.0
    # image 2: all four valid, error 1 on one pixel -> 1 / 4
    M[2, 0, 0] = 1.0
    W[2] = 1
    loss, used = geo_loss(R, M, W)
    assert used.item() == 2
    assert loss.item() == pytest.approx((0.13 + 0.25) / 2)


def test_geo_loss_without_valid_image_is_zero_and_backpropagates():
    R = torch.rand(2, 4, 4, requires_grad=True)
    loss, used = geo_loss(R, torch.rand(2, 4, 4), torch.zeros(2, 4, 4))
    assert used.item() == 0 and loss.item() == 0.0
    loss.backward()
    assert torch.equal(R.grad, torch.zeros_like(R))


def test_geo_loss_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match="one shape"):
        geo_loss(torch.zeros(2, 4, 4), torch.zeros(2, 4, 5), torch.zeros(2, 4, 4))


def test_kl_is_frozen_to_adapted_and_batch_mean():
    z_f = torch.tensor([[0.0, 1.0, 2.0], [1.0, 1.0, 1.0]])
    z_a = torch.tensor([[2.0, 1.0, 0.0], [0.0, 0.0, 3.0]])
    p, q = z_f.softmax(-1), z_a.softmax(-1)
    forward = (p * (p.log() - q.log())).sum(-1)  # KL(p_frozen || q_adapt) per image
    backward = (q * (q.log() - p.log())).sum(-1)
    assert kl_loss(z_f, z_a).item() == pytest.approx(forward.mean().item(), rel=1e-6)
    assert not math.isclose(forward.mean().item(), backward.mean().item(), rel_tol=1e-3)  # direction matters
    assert kl_loss(z_f, z_f).item() == pytest.approx(0.0, abs=1e-7)
    masked = kl_loss(z_f, z_a, torch.tensor([False, True]))
    assert masked.item() == pytest.approx(forward[1].item(), rel=1e-6)
    assert kl_loss(z_f, z_a, torch.tensor([False, False])).item() == 0.0


def test_warmup_cosine_schedule():
    total, warm = 100, 5
    factors = [warmup_cosine(s, total, warm) for s in range(total + 3)]
    assert factors[0] == pytest.approx(1 / 5) and factors[4] == pytest.approx(1.0)
    assert factors[5] == pytest.approx(1.0)  # first step of the cosine is the peak
    assert factors[5 + 95 // 2] == pytest.approx(0.5 * (1 + math.cos(math.pi * 47 / 95)))
    assert factors[total] == pytest.approx(0.0, abs=1e-12) and factors[total + 2] == pytest.approx(0.0, abs=1e-12)
    assert all(a >= b for a, b in zip(factors[5:], factors[6:]))  # monotone after warm-up
    assert warmup_cosine(100, 100, 0, min_factor=0.1) == pytest.approx(0.1)
    with pytest.raises(ValueError, match="warmup_steps"):
        warmup_cosine(0, 10, 11)
