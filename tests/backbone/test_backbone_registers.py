"""Register models: presets, token layout, parity with Dinov2WithRegistersModel, release/timm round trips."""

import warnings

import pytest
import torch
from safetensors.torch import save_file

from gaft.adapters import VPTDeep
from gaft.backbone import (
    RandomInitWarning,
    WeightsFormatError,
    attention_rollout,
    build_backbone,
    count_register_tokens,
    detect_format,
    resize_pos_embed,
)
from gaft.heads.pooling import pool_features

# parameters at 518 px (1 + 37·37 position entries), mask_token included: the hub models' counts
RELEASE_SIZES = {
    "dinov2_vits14": (384, 12, 6, 22_056_576),
    "dinov2_vitb14": (768, 12, 12, 86_580_480),
    "dinov2_vitl14": (1024, 24, 16, 304_368_640),
}


@pytest.mark.parametrize("name", sorted(RELEASE_SIZES))
@pytest.mark.parametrize("registers", [0, 4])
def test_release_presets(name, registers):
    dim, depth, heads, count = RELEASE_SIZES[name]
    model = build_backbone(name + ("_reg" if registers else ""), img_size=518, device="meta")
    assert (model.embed_dim, model.depth, model.num_heads, model.patch_size) == (dim, depth, heads, 14)
    assert model.grid_size == (37, 37) and model.pos_embed.shape == (1, 1 + 37 * 37, dim)
    assert model.num_register_tokens == registers and model.num_prefix_tokens == 1 + registers
    assert ("register_tokens" in model.state_dict()) == bool(registers)
    assert sum(p.numel() for p in model.parameters()) == count + registers * dim
    assert model.blocks[-1].ls2.gamma.shape == (dim,)


def randomised(name: str = "tiny_reg", seed: int = 0, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RandomInitWarning)
        model = build_backbone(name, seed=seed, **kwargs).eval()
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for param in model.parameters():
            param.add_(torch.randn(param.shape, generator=gen) * 0.1)
    return model


def test_registers_follow_cls_without_position_embedding():
    model = randomised()
    x = torch.randn(2, 3, 224, 224)
    tokens = model.prepare_tokens(x)  # [B, 1 + 4 + 256, D]
    assert tokens.shape == (2, 261, 32)
    assert torch.equal(tokens[:, 1:5], model.register_tokens.expand(2, -1, -1))
    torch.testing.assert_close(tokens[:, 0], (model.cls_token + model.pos_embed[:, :1])[:, 0].expand(2, -1))
    torch.testing.assert_close(tokens[:, 5:], model.patch_embed(x) + model.pos_embed[:, 1:])
    out = model(x, return_attention=True)
    assert out.num_prefix_tokens == 5 and out.patches.shape == (2, 256, 32)
    assert out.attentions[0].shape == (2, 261, 261)


def test_rollout_and_pooling_skip_registers():
    model = randomised()
    with torch.no_grad():
        out = model(torch.randn(2, 3, 224, 224), return_attention=True)
    a, R = attention_rollout(out.attentions, out.num_prefix_tokens, model.grid_size, out_size=None)
    assert a.shape == (2, 256) and R.shape == (2, 16, 16)
    # the CLS row of the explicit product, patch columns only (registers are prefix tokens)
    eye = torch.eye(261)
    product = eye.expand(2, -1, -1)
    for attn in out.attentions:
        tilde = 0.5 * attn + 0.5 * eye
        product = (tilde / tilde.sum(-1, keepdim=True)) @ product
    torch.testing.assert_close(a, product[:, 0, 5:])
    assert a.sum(1).max() < 1.0  # mass on CLS and the registers is not a patch's
    assert pool_features(out.cls, out.patches, a, "rollout").shape == (2, 32)


def test_vpt_prompts_sit_between_cls_and_registers():
    model = randomised()
    VPTDeep(num_prompts=3).inject(model)
    x = torch.randn(1, 3, 224, 224)
    seen = []
    model.prompt_provider.register_forward_pre_hook(lambda module, args: seen.append(args[1].shape))
    out = model(x, return_attention=True)
    assert out.num_prefix_tokens == 1 + 3 + 4 and out.patches.shape == (1, 256, 32)
    assert out.attentions[0].shape == (1, 264, 264)
    assert seen[0] == (1, 261, 32) and seen[1] == (1, 264, 32)  # block 1 sees block 0's prompts
    a, _ = attention_rollout(out.attentions, out.num_prefix_tokens, model.grid_size, out_size=None)
    assert a.shape == (1, 256)


# Hugging Face Dinov2WithRegistersModel ---------------------------------------------------------------
def hf_registers_model(image_size: int = 224, eps: float = 1e-6):
    transformers = pytest.importorskip("transformers")
    config = transformers.Dinov2WithRegistersConfig(
        hidden_size=32, num_hidden_layers=2, num_attention_heads=2, mlp_ratio=4, image_size=image_size,
        patch_size=14, layer_norm_eps=eps, num_register_tokens=4, attn_implementation="eager",
    )
    model = transformers.Dinov2WithRegistersModel(config).eval()
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for name, param in model.named_parameters():
            noise = torch.randn(param.shape, generator=gen) * 0.2
            param.copy_(noise + 1.0 if param.ndim == 1 and not name.endswith("bias") else noise)
    return model


def assert_hf_parity(model, hf, x, atol=1e-4):
    with torch.no_grad():
        ref = hf(pixel_values=x).last_hidden_state  # [B, 1 + 4 + P, D], layernormed
        for out in (model(x), model(x, return_attention=True)):
            assert (out.cls - ref[:, 0]).abs().max() <= atol
            assert (out.patches - ref[:, 5:]).abs().max() <= atol


def test_hf_registers_parity(tmp_path):
    hf = hf_registers_model()
    sd = hf.state_dict()
    assert detect_format(sd) == "hf" and count_register_tokens(sd) == 4
    save_file({k: v.contiguous() for k, v in sd.items()}, str(tmp_path / "w.safetensors"))
    model = build_backbone("tiny_reg", weights=tmp_path / "w.safetensors").eval()
    torch.testing.assert_close(model.register_tokens.detach(), hf.embeddings.register_tokens.detach())
    assert_hf_parity(model, hf, torch.randn(2, 3, 224, 224))


def test_hf_registers_features_at_other_sizes(tmp_path):
    # transformers resamples the stored 37×37 grid per input (by size, antialiased); gaft the same
    hf = hf_registers_model(image_size=518)
    save_file({k: v.contiguous() for k, v in hf.state_dict().items()}, str(tmp_path / "w.safetensors"))
    model = build_backbone("tiny_reg", weights=tmp_path / "w.safetensors").eval()
    for size in ((448, 448), (280, 420)):
        assert_hf_parity(model, hf, torch.randn(1, 3, *size))


def test_hf_registers_directory_518_grid_antialiased(tmp_path):
    # a 518 px checkpoint run at 224: transformers resizes by size with antialias, gaft at load the same way
    hf = hf_registers_model(image_size=518, eps=1e-2)
    hf.config.save_pretrained(tmp_path)
    sd = {f"dinov2_with_registers.{k}": v for k, v in hf.state_dict().items()}  # as in ...ForImageClassification
    sd["classifier.weight"] = torch.zeros(2, 64)
    torch.save(sd, tmp_path / "pytorch_model.bin")
    model = build_backbone("tiny_reg", weights=tmp_path).eval()
    assert model.norm.eps == 1e-2
    assert (model.pos_embed_interpolation, model.pos_embed_antialias) == ("size", True)
    x = torch.randn(2, 3, 224, 224)
    assert_hf_parity(model, hf, x)
    # without the antialias the features are not transformers' (the test can tell the rules apart)
    plain = build_backbone("tiny_reg", weights=tmp_path, pos_embed_antialias=False).eval()
    with torch.no_grad():
        assert (plain(x).patches - hf(pixel_values=x).last_hidden_state[:, 5:]).abs().max() > 1e-3


# release and timm layouts ----------------------------------------------------------------------------
def to_timm(sd: dict) -> dict:
    """gaft/release → timm's vit_*_reg4_dinov2 (no_embed_class), as timm's _convert_dinov2 does it."""
    out = {k: v for k, v in sd.items() if k not in ("mask_token", "register_tokens", "cls_token", "pos_embed")}
    out["reg_token"] = sd["register_tokens"]
    out["cls_token"] = sd["cls_token"] + sd["pos_embed"][:, :1]
    out["pos_embed"] = sd["pos_embed"][:, 1:]
    return out


def test_release_registers_round_trip(tmp_path):
    model = randomised(seed=1)
    sd = model.state_dict()
    assert detect_format(sd) == "dinov2" and count_register_tokens(sd) == 4
    torch.save({"model": sd}, tmp_path / "dinov2_tiny_reg4_pretrain.pth")
    loaded = build_backbone("tiny_reg", weights=tmp_path / "dinov2_tiny_reg4_pretrain.pth").eval()
    x = torch.randn(2, 3, 224, 224)
    with torch.no_grad():
        # the same layout, values and forward in the same process: a rerun, so bit-equal
        for a, b in ((loaded(x), model(x)), (loaded(x, return_attention=True), model(x, return_attention=True))):
            torch.testing.assert_close(a.cls, b.cls, atol=0, rtol=0)
            torch.testing.assert_close(a.patches, b.patches, atol=0, rtol=0)
    assert torch.equal(loaded.register_tokens, model.register_tokens)


def test_timm_registers_round_trip(tmp_path):
    model = randomised(seed=2)
    sd = to_timm(model.state_dict())
    assert detect_format(sd) == "timm" and count_register_tokens(sd) == 4
    save_file({k: v.contiguous() for k, v in sd.items()}, str(tmp_path / "timm.safetensors"))
    loaded = build_backbone("tiny_reg", weights=tmp_path / "timm.safetensors").eval()
    assert torch.equal(loaded.pos_embed[:, :1], torch.zeros(1, 1, 32))  # timm folded it into cls_token
    x = torch.randn(2, 3, 224, 224)
    with torch.no_grad():
        # timm's layout folds the CLS position into cls_token: another code path than the native model, so
        # within 1e-5 of the features' scale (the reproducibility contract promises bits only for reruns)
        for got, ref in ((loaded(x).cls, model(x).cls), (loaded(x).patches, model(x).patches)):
            assert (got - ref).abs().max() <= 1e-5 * ref.std()


def test_register_checkpoints_from_37x37_grid(tmp_path):
    sd = randomised(seed=3).state_dict()
    sd["pos_embed"] = torch.randn(1, 1 + 37 * 37, 32)
    torch.save(sd, tmp_path / "release.pth")
    save_file({k: v.contiguous() for k, v in to_timm(sd).items()}, str(tmp_path / "timm.safetensors"))
    expected = resize_pos_embed(sd["pos_embed"], (16, 16), antialias=True)  # both: by size, antialiased
    release = build_backbone("tiny_reg", weights=tmp_path / "release.pth")
    assert (release.pos_embed_interpolation, release.pos_embed_antialias) == ("size", True)
    assert release.pos_embed_grid == (37, 37)
    torch.testing.assert_close(release.pos_embed_for(16, 16), expected)
    timm = build_backbone("tiny_reg", weights=tmp_path / "timm.safetensors")
    assert timm.pos_embed_grid == (37, 37)  # timm's no-CLS grid, a zero CLS entry inserted
    torch.testing.assert_close(timm.pos_embed_for(16, 16)[:, 1:], expected[:, 1:])


def test_register_count_mismatch_names_the_presets(tmp_path):
    torch.save(randomised().state_dict(), tmp_path / "reg.pth")
    with pytest.raises(WeightsFormatError, match=r"reg.pth: the weights carry 4 register tokens, the backbone has 0.*"
                                                 r"dinov2_vits14_reg"):
        build_backbone("tiny", weights=tmp_path / "reg.pth")
    torch.save(randomised("tiny").state_dict(), tmp_path / "plain.pth")
    with pytest.raises(WeightsFormatError, match="carry 0 register tokens, the backbone has 4"):
        build_backbone("tiny_reg", weights=tmp_path / "plain.pth")
