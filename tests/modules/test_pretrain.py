"""``gaft pretrain``: geometry targets, augmentation, the command end to end (weights, card, cache, resume,
refusals) and distillation from a random-weight ViT-S/14 teacher."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from pretrain_fixtures import pretrain_corpus

from gaft.camera import Camera
from gaft.cli import main as gaft
from gaft.priors.geometry import plane_from_pose
from gaft.priors.targets import flip_targets, geometry_targets

SIZE = 28  # 2x2 patches of the tiny ViT: the command's mechanics, not its learning


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    return pretrain_corpus(tmp_path_factory)


def _ground_depth(camera: Camera, plane) -> np.ndarray:
    """z-depth of every pixel's ray on the plane (0 where the ray misses it: the sky)."""
    rx, ry = camera.rays()
    n = np.asarray(plane.normal)
    gain = n[0] * rx[None, :] + (n[1] * ry + n[2])[:, None]  # n·ray per pixel
    with np.errstate(divide="ignore"):
        depth = np.where(gain < -1e-6, -plane.offset / gain, 0.0)
    return np.where(depth < 10.0, depth, 0.0).astype(np.float32)


def test_targets_of_flat_ground_and_a_lower_plane():
    camera = Camera(fx=60.0, fy=60.0, cx=27.5, cy=27.5, width=56, height=56)
    plane = plane_from_pose(0.4, 25.0)
    depth = _ground_depth(camera, plane)
    t = geometry_targets(depth, camera, plane, patch=14)
    assert t.values.shape == (5, 4, 4) and t.masks.shape == (3, 4, 4)
    height_cells = t.masks[2] > 0
    assert height_cells.sum() >= 8  # the lower half of the image sees ground
    np.testing.assert_allclose(t.values[4][height_cells], 0.0, atol=2e-3)  # on the plane: height 0
    normal_cells = t.masks[1] > 0
    for k in range(3):  # the ground's normal, facing the camera
        np.testing.assert_allclose(t.values[1 + k][normal_cells], plane.normal[k], atol=2e-2)
    assert (t.values[0][t.masks[0] > 0] > 0).all()
    # the same depth against a plane 0.2 m lower: everything stands 0.2 m above it
    lower = plane_from_pose(0.6, 25.0)
    raised = geometry_targets(depth, camera, lower, patch=14)
    np.testing.assert_allclose(raised.values[4][height_cells], 0.2, atol=2e-3)
    # no plane: no height target, depth and normals kept
    none = geometry_targets(depth, camera, None, patch=14)
    assert none.masks[2].sum() == 0 and none.masks[0].sum() == t.masks[0].sum()


def test_flip_mirrors_cells_and_negates_the_normal_x():
    rng = np.random.default_rng(0)
    values, masks = rng.normal(size=(5, 3, 4)).astype(np.float32), (rng.random((3, 3, 4)) > 0.5).astype(np.float32)
    fv, fm = flip_targets(values, masks)
    np.testing.assert_array_equal(fv[1], -values[1][:, ::-1])
    np.testing.assert_array_equal(fv[4], values[4][:, ::-1])
    back = flip_targets(fv, fm)
    np.testing.assert_array_equal(back[0], values)
    np.testing.assert_array_equal(back[1], masks)


def test_augment_flips_images_and_targets_together():
    from gaft.modules.pretrain import augment

    g = torch.Generator().manual_seed(3)
    images = torch.randint(0, 256, (16, 28, 28, 3), dtype=torch.uint8)
    targets, masks = torch.randn(16, 5, 2, 2), (torch.rand(16, 3, 2, 2) > 0.3).float()
    x, t, m = augment(images, targets, masks, g, flip=True, jitter=0.0)
    plain = images.permute(0, 3, 1, 2).float() / 255.0
    mirrored = [bool(torch.equal(x[b], plain[b].flip(-1))) and not torch.equal(x[b], plain[b]) for b in range(16)]
    assert 0 < sum(mirrored) < 16
    for b in range(16):
        expected = flip_targets(targets[b].numpy(), masks[b].numpy()) if mirrored[b] else (targets[b], masks[b])
        np.testing.assert_array_equal(t[b].numpy(), np.asarray(expected[0]))
        np.testing.assert_array_equal(m[b].numpy(), np.asarray(expected[1]))


def _argv(corpus, out, *extra):
    return ["pretrain", "--out", str(out), "--data.root", str(corpus), "--backbone.name", "tiny",
            "--backbone.img_size", str(SIZE), "--data.size", str(SIZE), "--data.batch_size", "4",
            "--data.num_workers", "0", "--max_steps", "4", "--val_every_n_steps", "2", "--progress", "false",
            "--preview_every_n_steps", "2", *extra]


@pytest.mark.e2e
def test_pretrain_writes_loadable_weights_card_cache_and_resumes(corpus, tmp_path, capsys, one_thread):
    from safetensors.torch import load_file

    from gaft.backbone import build_backbone

    out = tmp_path / "pre"
    assert gaft(_argv(corpus, out)) == 0
    card = json.loads((out / "backbone.card.json").read_text())
    assert card["objective"] == "geometry" and card["steps"] == 4 and card["backbone"]["name"] == "tiny"
    assert card["corpus"]["manifest_sha256"] and card["corpus"]["frames"]["train"] > 0
    assert np.isfinite(card["final_losses"]["val/loss"]) and "val/height" in card["final_losses"]
    assert card["gaft_version"] and card["weights_sha256"]
    assert list((out / "tensorboard").glob("events.out.tfevents.*"))
    # the release layout: every backbone key, no head, loads through --model.backbone.weights
    state = load_file(str(out / "backbone.safetensors"))
    assert "mask_token" in state and not any(k.startswith(("geometry_head", "backbone.")) for k in state)
    vit = build_backbone("tiny", out / "backbone.safetensors", img_size=SIZE)
    for key, value in vit.state_dict().items():
        torch.testing.assert_close(value, state[key], rtol=0, atol=0)  # loaded as written: no resize at this grid
    # a second run with the same settings is the cache
    capsys.readouterr()
    assert gaft(_argv(corpus, out)) == 0
    assert "already pretrained" in capsys.readouterr().out
    # more steps continue from last.ckpt
    assert gaft(_argv(corpus, out, "--max_steps", "6")) == 0
    assert json.loads((out / "backbone.card.json").read_text())["steps"] == 6
    assert torch.load(out / "checkpoints" / "last.ckpt", weights_only=False)["global_step"] == 6
    # other settings are refused, naming the key
    capsys.readouterr()
    assert gaft(_argv(corpus, out, "--lr", "0.01")) == 2
    err = capsys.readouterr().err
    assert "other settings" in err and "lr" in err and "Traceback" not in err


@pytest.mark.e2e
def test_distillation_from_a_random_vits14_teacher(corpus, tmp_path, one_thread):
    from gaft.backbone import build_backbone

    teacher = build_backbone("dinov2_vits14", img_size=SIZE)  # random weights, release layout
    path = tmp_path / "teacher.pth"
    torch.save(teacher.state_dict(), path)
    out = tmp_path / "distilled"
    argv = _argv(corpus, out, "--objective", "geometry+distill", "--teacher", str(path), "--max_steps", "2")
    assert gaft(argv) == 0
    card = json.loads((out / "backbone.card.json").read_text())
    assert card["teacher"]["name"] == "dinov2_vits14" and len(card["teacher"]["sha256"]) == 64
    losses = card["final_losses"]
    assert 0.0 <= losses["val/distill_cls"] <= 2.0 and 0.0 <= losses["val/distill_patches"] <= 2.0
    assert np.isfinite(losses["val/geometry"])
    build_backbone("tiny", out / "backbone.safetensors", img_size=SIZE)  # the student alone


def test_distill_without_a_teacher_and_a_missing_corpus_are_one_line_errors(corpus, tmp_path, capsys):
    assert gaft(_argv(corpus, tmp_path / "a", "--objective", "distill")) == 2
    err = capsys.readouterr().err
    assert "needs a teacher" in err and "--teacher" in err and "Traceback" not in err
    assert gaft(_argv(tmp_path / "nowhere", tmp_path / "b")) == 2
    err = capsys.readouterr().err
    assert "manifest" in err and "Traceback" not in err and not (tmp_path / "b").exists()
