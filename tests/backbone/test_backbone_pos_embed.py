"""Position-grid resize rules: the release's offset rule against its definition, defaults per format."""

import hashlib
import json
import math
import warnings

import pytest
import torch
import torch.nn.functional as F
from backbone_fixtures import parse_backbone
from safetensors.torch import save_file

from gaft.backbone import BackboneConfig, RandomInitWarning, build_backbone, pos_embed_rule, resize_pos_embed


def cubic_weights(t: float, A: float = -0.75) -> list[float]:
    """Keys' cubic convolution weights of the taps at offsets -1, 0, 1, 2 from floor(x), t = x - floor(x)."""

    def near(d):  # |d| <= 1
        return ((A + 2) * d - (A + 3)) * d * d + 1

    def far(d):  # 1 < |d| < 2
        return ((A * d - 5 * A) * d + 8 * A) * d - 4 * A

    return [far(t + 1), near(t), near(1 - t), far(2 - t)]


def resample_matrix(n_in: int, n_out: int, step: float) -> torch.Tensor:
    """[n_out, n_in] bicubic resampling (align_corners=False, taps clamped at the border) where output i
    samples the source at (i + 0.5)·step − 0.5."""
    W = torch.zeros(n_out, n_in, dtype=torch.float64)
    for i in range(n_out):
        x = (i + 0.5) * step - 0.5
        x0 = math.floor(x)
        for k, w in zip(range(-1, 3), cubic_weights(x - x0)):
            W[i, min(max(x0 + k, 0), n_in - 1)] += w
    return W


def release_reference(pos: torch.Tensor, grid: tuple[int, int], offset: float = 0.1) -> torch.Tensor:
    """DINOv2's interpolate_pos_encoding from its definition: F.interpolate with
    scale_factor s = (g + offset)/M per axis keeps floor(M·s) = g outputs but samples with step 1/s."""
    M = math.isqrt(pos.shape[1] - 1)
    patch = pos[0, 1:].double().reshape(M, M, -1)  # [M, M, D]
    rows = resample_matrix(M, grid[0], M / (grid[0] + offset))
    cols = resample_matrix(M, grid[1], M / (grid[1] + offset))
    out = torch.einsum("ik,kld,jl->ijd", rows, patch, cols).reshape(1, grid[0] * grid[1], -1)
    return torch.cat([pos[:, :1].double(), out], dim=1).float()


def smooth_pos_embed(dim: int, seed: int = 0, side: int = 37) -> torch.Tensor:
    """[1, 1 + side², dim]: a smooth field (as trained position embeddings are) of unit scale."""
    gen = torch.Generator().manual_seed(seed)
    coarse = F.interpolate(torch.randn(1, dim, 6, 6, generator=gen), size=(side, side), mode="bicubic")
    patch = (coarse / coarse.std()).permute(0, 2, 3, 1).reshape(1, side * side, dim)
    return torch.cat([torch.randn(1, 1, dim, generator=gen), patch], dim=1)


@pytest.mark.parametrize("grid", [(16, 16), (16, 24)], ids=["224px", "224x336px"])
def test_release_rule_matches_its_definition_vits14(grid):
    pos = smooth_pos_embed(384)  # ViT-S/14 width, the release's 37×37 grid
    out = resize_pos_embed(pos, grid, interpolation="release")
    assert out.shape == (1, 1 + grid[0] * grid[1], 384)
    assert torch.equal(out[:, 0], pos[:, 0])
    torch.testing.assert_close(out, release_reference(pos, grid), atol=2e-5, rtol=0)
    # the same reference without the offset is interpolation by size: the reference is the right one
    torch.testing.assert_close(resize_pos_embed(pos, grid), release_reference(pos, grid, offset=0.0), atol=2e-5,
                               rtol=0)
    # and the offset is no rounding detail: on a unit-scale field it moves the grid by several percent
    assert (out - resize_pos_embed(pos, grid)).abs().max() > 0.1


def test_release_rule_is_the_release_call():
    pos = smooth_pos_embed(8, seed=1)
    grid = pos[:, 1:].reshape(1, 37, 37, 8).permute(0, 3, 1, 2)
    for g, antialias in ((16, False), (40, False), (16, True)):
        ref = F.interpolate(grid, scale_factor=((g + 0.1) / 37, (g + 0.1) / 37), mode="bicubic",
                            antialias=antialias)
        out = resize_pos_embed(pos, (g, g), interpolation="release", antialias=antialias)
        torch.testing.assert_close(out[0, 1:], ref[0].permute(1, 2, 0).reshape(g * g, 8))


def test_size_rule_with_antialias_is_timms_call():
    pos = smooth_pos_embed(8, seed=2)
    grid = pos[:, 1:].reshape(1, 37, 37, 8).permute(0, 3, 1, 2)
    ref = F.interpolate(grid, size=(16, 20), mode="bicubic", antialias=True)  # timm's resample_abs_pos_embed
    out = resize_pos_embed(pos, (16, 20), antialias=True)
    torch.testing.assert_close(out[0, 1:], ref[0].permute(1, 2, 0).reshape(320, 8))
    assert not torch.allclose(out, resize_pos_embed(pos, (16, 20)), atol=1e-3)


def test_same_grid_is_left_alone_and_unknown_rule_is_named():
    pos = smooth_pos_embed(4, side=16)
    assert resize_pos_embed(pos, (16, 16), interpolation="release") is pos  # as the release short-cuts
    with pytest.raises(ValueError, match="unknown position-embedding interpolation 'area'.*release, size"):
        resize_pos_embed(pos, (8, 8), interpolation="area")
    with pytest.raises(ValueError, match="unknown pos_embed_interpolation 'nearest'"):
        build_backbone("tiny", device="meta", pos_embed_interpolation="nearest")


def release_file(tmp_path, name="dinov2_vits14", **overrides):
    """A random release-format checkpoint with the release's 37×37 grid (one block: ViT-S/14 widths)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RandomInitWarning)
        model = build_backbone(name, img_size=518, depth=1, **overrides)
    sd = model.state_dict()
    sd["pos_embed"] = smooth_pos_embed(model.embed_dim)
    path = tmp_path / f"{name}_pretrain.pth"
    torch.save(sd, path)
    return path, sd


def test_release_checkpoint_loads_with_the_release_rule(tmp_path):
    path, sd = release_file(tmp_path)
    model = build_backbone("dinov2_vits14", weights=path, depth=1).eval()
    assert (model.pos_embed_interpolation, model.pos_embed_antialias) == ("release", False)
    # the stored 37×37 grid is kept; the working grid is resampled from it
    assert model.pos_embed_grid == (37, 37) and model.grid_size == (16, 16)
    assert torch.equal(model.pos_embed.detach(), sd["pos_embed"])
    torch.testing.assert_close(model.pos_embed_for(16, 16), release_reference(sd["pos_embed"], (16, 16)), atol=2e-5,
                               rtol=0)
    # a non-square input is resampled from the stored grid by the same rule (not from the working grid)
    tokens = model.prepare_tokens(torch.zeros(1, 3, 224, 336))
    bias = model.patch_embed.proj.bias.detach()
    expected = release_reference(sd["pos_embed"], (16, 24))
    torch.testing.assert_close(tokens[0, 1:].detach(), expected[0, 1:] + bias, atol=2e-5, rtol=0)
    # the config can ask for interpolation by size instead
    config = BackboneConfig(weights=str(path), depth=1, pos_embed_interpolation="size")
    by_size = config.build()
    assert by_size.pos_embed_interpolation == "size"
    torch.testing.assert_close(by_size.pos_embed_for(16, 16), resize_pos_embed(sd["pos_embed"], (16, 16)))


def test_default_rule_per_format(tmp_path):
    _, release = release_file(tmp_path)
    _, release_reg = release_file(tmp_path, "dinov2_vits14_reg")
    timm = {k: v for k, v in release.items() if k != "mask_token"}
    hf = {"embeddings.patch_embeddings.projection.weight": release["patch_embed.proj.weight"]}
    hf_reg = {**hf, "embeddings.register_tokens": release_reg["register_tokens"]}
    assert pos_embed_rule(release) == ("release", False)  # torch hub: interpolate_offset 0.1
    assert pos_embed_rule(release_reg) == ("size", True)  # torch hub _reg: offset 0, antialias
    assert pos_embed_rule(timm) == ("size", True)
    assert pos_embed_rule({**timm, "reg_token": release_reg["register_tokens"]}) == ("size", True)
    assert pos_embed_rule(hf) == ("size", False)
    assert pos_embed_rule(hf_reg) == ("size", True)
    assert pos_embed_rule({"odd": torch.zeros(1)}) == ("size", False)


def test_explicit_antialias_overrides_the_format(tmp_path):
    path, sd = release_file(tmp_path)
    model = build_backbone("dinov2_vits14", weights=path, depth=1, pos_embed_antialias=True)
    assert (model.pos_embed_interpolation, model.pos_embed_antialias) == ("release", True)
    expected = resize_pos_embed(sd["pos_embed"], (16, 16), interpolation="release", antialias=True)
    torch.testing.assert_close(model.pos_embed_for(16, 16), expected)
    save_file({k: v for k, v in sd.items() if k != "mask_token"}, str(tmp_path / "timm.safetensors"))
    timm = build_backbone("dinov2_vits14", weights=tmp_path / "timm.safetensors", depth=1)
    torch.testing.assert_close(timm.pos_embed_for(16, 16), resize_pos_embed(sd["pos_embed"], (16, 16), antialias=True))


def test_random_backbone_resizes_by_size_and_keeps_its_hash():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RandomInitWarning)
        model = build_backbone("tiny")
    assert (model.pos_embed_interpolation, model.pos_embed_antialias) == ("size", False)
    # the hash recorded in adapter files and feature caches before the resize settings existed
    before = {"name": "tiny", "weights": None, "img_size": 224, "depth": None, "embed_dim": None, "num_heads": None,
              "seed": 0}
    expected = hashlib.sha256(json.dumps({"random_init": before}, sort_keys=True).encode()).hexdigest()
    assert BackboneConfig(name="tiny").weights_hash() == expected
    assert BackboneConfig(name="tiny", pos_embed_interpolation="release").weights_hash() != expected
    assert BackboneConfig(name="tiny", pos_embed_antialias=False).weights_hash() != expected
    # how weights are found is no part of what they are
    assert BackboneConfig(name="tiny", offline=True).weights_hash() == expected


def test_config_settings_are_cli_values():
    config = parse_backbone(["--backbone", "{name: tiny}", "--backbone.pos_embed_interpolation", "release",
                             "--backbone.pos_embed_antialias", "true"])
    assert config == BackboneConfig(name="tiny", pos_embed_interpolation="release", pos_embed_antialias=True)
    with pytest.raises(SystemExit):
        parse_backbone(["--backbone", "{name: tiny, pos_embed_interpolation: bilinear}"])
