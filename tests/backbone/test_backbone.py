"""DINOv2 ViT: forward paths, presets, config and hashing."""

import hashlib
import warnings

import pytest
import torch
from backbone_fixtures import parse_backbone

from gaft.backbone import BackboneConfig, RandomInitWarning, VisionTransformer, build_backbone, resize_pos_embed


def tiny(**kwargs) -> VisionTransformer:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RandomInitWarning)
        return build_backbone("tiny", **kwargs).eval()


def test_grid_and_shapes():
    model = tiny()
    assert model.grid_size == (16, 16) and model.num_patches == 256
    out = model(torch.randn(2, 3, 224, 224), return_attention=True)
    assert out.cls.shape == (2, 32) and out.patches.shape == (2, 256, 32)
    assert out.num_prefix_tokens == 1
    assert len(out.attentions) == 2 and out.attentions[0].shape == (2, 257, 257)
    torch.testing.assert_close(out.attentions[1].sum(-1), torch.ones(2, 257))


def test_fused_and_explicit_attention_agree():
    model = tiny()
    x = torch.randn(2, 3, 224, 224)
    with torch.no_grad():
        fused = model(x)
        explicit = model(x, return_attention=True)
    assert fused.attentions is None
    torch.testing.assert_close(fused.cls, explicit.cls, atol=1e-5, rtol=0)
    torch.testing.assert_close(fused.patches, explicit.patches, atol=1e-5, rtol=0)


def test_attention_is_head_mean_of_softmax():
    model = tiny()
    x = torch.randn(1, 3, 28, 42)  # 2×3 grid: exercises the runtime position resize too
    tokens = model.prepare_tokens(x)
    block = model.blocks[0]
    h = block.norm1(tokens)
    q, k, _ = block.attn.qkv(h).reshape(1, 7, 3, 2, 16).permute(2, 0, 3, 1, 4)
    expected = torch.softmax(q @ k.transpose(-2, -1) / 4.0, dim=-1).mean(1)  # head_dim 16 → scale 1/4
    got = model(x, return_attention=True).attentions[0]
    torch.testing.assert_close(got, expected, atol=1e-6, rtol=1e-5)


def test_bad_input_size():
    with pytest.raises(ValueError, match="not a multiple of the patch size 14"):
        tiny()(torch.randn(1, 3, 225, 224))


def test_vits14_preset_sizes():
    model = build_backbone("dinov2_vits14", device="meta")
    assert (model.depth, model.embed_dim, model.num_heads, model.patch_size) == (12, 384, 6, 14)
    assert model.pos_embed.shape == (1, 257, 384)
    assert model.blocks[11].attn.qkv.weight.shape == (1152, 384)
    assert model.blocks[0].norm1.eps == 1e-6
    assert model.blocks[0].ls1.gamma.device.type == "meta"


def test_unknown_preset_lists_known():
    with pytest.raises(ValueError, match="known backbones: .*dinov2_vits14.*tiny"):
        build_backbone("vit_huge")


def test_random_init_warns_and_is_seeded():
    with pytest.warns(RandomInitWarning, match="not DINOv2"):
        a = build_backbone("tiny", seed=3)
    b = tiny(seed=3)
    c = tiny(seed=4)
    assert torch.equal(a.blocks[0].attn.qkv.weight, b.blocks[0].attn.qkv.weight)
    assert not torch.equal(a.blocks[0].attn.qkv.weight, c.blocks[0].attn.qkv.weight)


def test_config_build_and_hash(tmp_path):
    config = BackboneConfig(name="tiny", depth=1, num_heads=4)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RandomInitWarning)
        model = config.build()
    assert (model.depth, model.num_heads, model.embed_dim) == (1, 4, 32)
    assert config.weights_hash() == BackboneConfig(name="tiny", depth=1, num_heads=4).weights_hash()
    assert config.weights_hash() != BackboneConfig(name="tiny", depth=1, num_heads=4, seed=1).weights_hash()

    path = tmp_path / "w.pth"
    torch.save(model.state_dict(), path)
    with_file = BackboneConfig(name="tiny", weights=str(path), depth=1, num_heads=4)
    assert with_file.weights_hash() == hashlib.sha256(path.read_bytes()).hexdigest()
    loaded = with_file.build()
    torch.testing.assert_close(loaded.pos_embed, model.pos_embed)


def test_resize_pos_embed_keeps_cls_and_matches_reference():
    pos = torch.randn(1, 1 + 37 * 37, 8)
    out = resize_pos_embed(pos, (16, 16))
    assert out.shape == (1, 257, 8)
    assert torch.equal(out[:, 0], pos[:, 0])
    grid = pos[:, 1:].reshape(1, 37, 37, 8).permute(0, 3, 1, 2)
    ref = torch.nn.functional.interpolate(grid, size=(16, 16), mode="bicubic", align_corners=False)
    torch.testing.assert_close(out[0, 1:], ref[0].permute(1, 2, 0).reshape(256, 8))
    # a constant embedding stays constant (bicubic weights sum to one)
    flat = resize_pos_embed(torch.ones(1, 1 + 37 * 37, 2), (16, 16))
    torch.testing.assert_close(flat, torch.ones(1, 257, 2))
    with pytest.raises(ValueError, match="not a square grid"):
        resize_pos_embed(torch.zeros(1, 1 + 10, 2), (2, 2))


def test_config_is_a_cli_value():
    config = parse_backbone(["--backbone", "{name: tiny, depth: 1}", "--backbone.weights", "w.pth"])
    assert config == BackboneConfig(name="tiny", weights="w.pth", depth=1)
