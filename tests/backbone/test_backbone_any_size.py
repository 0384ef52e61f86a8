"""The released model's features at every input size: the stored grid resampled per size, by the format's rule.

References are written here from the definitions: Meta's ``interpolate_pos_encoding`` (bicubic with
``scale_factor`` (g + 0.1)/37, Keys' A = -0.75) for the plain release, antialiased bicubic by size
(PIL's filter, A = -0.5, support scaled by the down-sampling factor) for its register models. A
reference backbone holds the resampled grid for exactly the input it is given, so nothing in it resizes;
the backbone under test is built at one size from a 37×37 checkpoint and run at another.
"""

import math
import warnings

import pytest
import torch
import torch.nn.functional as F
from test_backbone_pos_embed import release_reference, smooth_pos_embed

from gaft.backbone import RandomInitWarning, VisionTransformer, build_backbone, resize_pos_embed

SIZES = [(224, 224), (448, 448), (518, 518), (224, 308), (280, 420)]
TINY = {"patch_size": 14, "embed_dim": 32, "depth": 2, "num_heads": 2}


def aa_filter(x: float, a: float = -0.5) -> float:
    x = abs(x)
    if x < 1:
        return ((a + 2) * x - (a + 3)) * x * x + 1
    return ((a * x - 5 * a) * x + 8 * a) * x - 4 * a if x < 2 else 0.0


def antialias_matrix(n_in: int, n_out: int) -> torch.Tensor:
    """[n_out, n_in] antialiased bicubic resampling by size: output i centred at (i + 0.5)·s, s = n_in/n_out,
    taps within 2·s, filter argument scaled by 1/s, weights normalised to sum 1."""
    scale = n_in / n_out
    support, inv = (2 * scale, 1 / scale) if scale >= 1 else (2.0, 1.0)
    W = torch.zeros(n_out, n_in, dtype=torch.float64)
    for i in range(n_out):
        centre = scale * (i + 0.5)
        lo, hi = max(int(centre - support + 0.5), 0), min(int(centre + support + 0.5), n_in)
        taps = [aa_filter((j - centre + 0.5) * inv) for j in range(lo, hi)]
        for j, w in zip(range(lo, hi), taps):
            W[i, j] = w / sum(taps)
    return W


def register_reference(pos: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
    M = math.isqrt(pos.shape[1] - 1)
    patch = pos[0, 1:].double().reshape(M, M, -1)
    out = torch.einsum("ik,kld,jl->ijd", antialias_matrix(M, grid[0]), patch, antialias_matrix(M, grid[1]))
    return torch.cat([pos[:, :1].double(), out.reshape(1, grid[0] * grid[1], -1)], dim=1).float()


def meta_reference(pos: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
    """Meta's interpolate_pos_encoding: the stored grid as it is for a square input of its own size, else
    the offset rule (at 37×37 the offset rule would move the samples, so the short cut matters)."""
    M = math.isqrt(pos.shape[1] - 1)
    return pos if tuple(grid) == (M, M) else release_reference(pos, grid)


REFERENCE = {"tiny": meta_reference, "tiny_reg": register_reference}


def test_antialias_formula_is_torchs():
    x = torch.randn(1, 3, 37, 37, dtype=torch.float64)
    for out in ((16, 22), (32, 32)):
        expected = F.interpolate(x, size=out, mode="bicubic", antialias=True, align_corners=False)
        got = torch.einsum("ik,bckl,jl->bcij", antialias_matrix(37, out[0]), x, antialias_matrix(37, out[1]))
        torch.testing.assert_close(got, expected, atol=1e-6, rtol=0)


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    """Random release-format checkpoints (plain and with registers) with a smooth 37×37 grid of unit scale."""
    out = {}
    for name in REFERENCE:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RandomInitWarning)
            model = build_backbone(name, img_size=518, seed=3)
        sd = model.state_dict()
        gen = torch.Generator().manual_seed(4)
        sd = {k: v + 0.1 * torch.randn(v.shape, generator=gen) for k, v in sd.items()}
        sd["pos_embed"] = smooth_pos_embed(32, seed=5)
        path = tmp_path_factory.mktemp("weights") / f"{name}.pth"
        torch.save(sd, path)
        out[name] = (path, sd)
    return out


def reference_features(name: str, sd: dict, size: tuple[int, int], x: torch.Tensor) -> torch.Tensor:
    """Patch tokens of a backbone whose stored grid is already ``size``'s, from the formula (no resize inside)."""
    grid = (size[0] // 14, size[1] // 14)
    ref = VisionTransformer(img_size=518, **TINY, num_register_tokens=4 if name == "tiny_reg" else 0,
                            pos_embed_grid=grid).eval()
    ref.load_state_dict({**sd, "pos_embed": REFERENCE[name](sd["pos_embed"], grid)})
    with torch.no_grad():
        return ref(x).patches


def assert_within_scale(got: torch.Tensor, ref: torch.Tensor, rel: float = 1e-4) -> None:
    # two code paths (F.interpolate in float32 inside the model, the float64 formula here): within a
    # tolerance of the features' scale, not bit-equal (reproducibility contract)
    scale = ref.std().item()
    assert (got - ref).abs().max().item() <= rel * scale


@pytest.mark.parametrize("name", sorted(REFERENCE))
@pytest.mark.parametrize("built", [224, 518])
def test_built_at_one_size_run_at_another_gives_the_release_features(checkpoints, name, built):
    path, sd = checkpoints[name]
    model = build_backbone(name, weights=path, img_size=built).eval()
    assert model.pos_embed_grid == (37, 37)
    gen = torch.Generator().manual_seed(6)
    for size in SIZES:
        x = torch.randn(1, 3, *size, generator=gen)
        with torch.no_grad():
            got = model(x).patches
        assert_within_scale(got, reference_features(name, sd, size, x))


def test_the_working_grid_as_a_source_would_be_far_off(checkpoints):
    # what an earlier gaft did (resize the 37×37 grid once to 16×16, then that to 32×32): several % away,
    # so the parity test above can tell the two apart
    path, sd = checkpoints["tiny"]
    x = torch.randn(1, 3, 448, 448, generator=torch.Generator().manual_seed(7))
    ref = reference_features("tiny", sd, (448, 448), x)
    twice = resize_pos_embed(resize_pos_embed(sd["pos_embed"], (16, 16), interpolation="release"), (32, 32),
                             interpolation="release")
    old = VisionTransformer(img_size=518, **TINY, pos_embed_grid=(32, 32)).eval()
    old.load_state_dict({**sd, "pos_embed": twice})
    with torch.no_grad():
        assert (old(x).patches - ref).abs().max() > 1e-2 * ref.std()


def test_hot_path_is_cached_and_never_stale(checkpoints):
    path, sd = checkpoints["tiny"]
    model = build_backbone("tiny", weights=path).eval()
    with torch.no_grad():
        first = model.pos_embed_for(16, 16)
        assert model.pos_embed_for(16, 16) is first  # the working size: one lookup after the first forward
        model.pos_embed.mul_(2.0)  # an in-place update (optimiser step, load_state_dict)
        torch.testing.assert_close(model.pos_embed_for(16, 16), 2 * first)
        model.double()
        assert model.pos_embed_for(16, 16).dtype == torch.float64
    model.requires_grad_(False)  # a frozen backbone (Stage 1, extraction) is cached with the gradient on too
    assert model.pos_embed_for(16, 16) is model.pos_embed_for(16, 16)
    # while the stored grid is trained, the resample is differentiable and not cached
    model.float().pos_embed.requires_grad_(True)
    model(torch.randn(1, 3, 224, 308)).patches.sum().backward()
    assert model.pos_embed.grad is not None and model.pos_embed.grad.abs().sum() > 0


def test_fixed_grid_refuses_other_sizes(checkpoints):
    model = build_backbone("tiny", weights=checkpoints["tiny"][0]).eval()
    model.fix_grid((16, 16))
    model(torch.zeros(1, 3, 224, 224))
    with pytest.raises(ValueError, match=r"fixed to a 16x16 patch grid \(224x224 px\); got 448x448: resize"):
        model(torch.zeros(1, 3, 448, 448))
    model.fix_grid(None)
    model(torch.zeros(1, 3, 448, 448))


def test_a_state_dict_saved_at_its_working_grid_still_loads(checkpoints):
    # files written before the stored grid was kept (bundles, checkpoints) hold the working grid
    path, sd = checkpoints["tiny"]
    model = build_backbone("tiny", weights=path).eval()
    old = {**sd, "pos_embed": model.pos_embed_for(16, 16).clone()}
    fresh = build_backbone("tiny", weights=path).eval()
    fresh.load_state_dict(old)
    assert fresh.pos_embed_grid == (16, 16) and fresh.pos_embed.shape == (1, 257, 32)
    x = torch.randn(1, 3, 224, 224)
    with torch.no_grad():
        torch.testing.assert_close(fresh(x).patches, model(x).patches)  # same values at the working size


def test_bundle_architecture_rebuilds_the_stored_grid(checkpoints):
    from gaft.deploy.bundle import architecture_of

    model = build_backbone("tiny", weights=checkpoints["tiny"][0])
    arch = architecture_of(model)
    assert arch["pos_embed_grid"] == [37, 37]
    with torch.device("meta"):
        assert VisionTransformer(**arch).pos_embed.shape == model.pos_embed.shape
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RandomInitWarning)
        assert "pos_embed_grid" not in architecture_of(build_backbone("tiny"))  # as recorded before
