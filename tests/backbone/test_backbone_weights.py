"""Weight formats: parity with Hugging Face Dinov2Model, release/timm round trips, errors."""

import json
import warnings

import pytest
import torch
from safetensors.torch import save_file

from gaft.backbone import (
    RandomInitWarning,
    WeightsFormatError,
    build_backbone,
    convert_state_dict,
    detect_format,
    resize_pos_embed,
)

transformers = pytest.importorskip("transformers")


def hf_model(image_size: int = 224, eps: float = 1e-6):
    """A small random Dinov2Model with every parameter randomised (LayerScale and LayerNorm included)."""
    config = transformers.Dinov2Config(
        hidden_size=32, num_hidden_layers=2, num_attention_heads=2, mlp_ratio=4, image_size=image_size,
        patch_size=14, layer_norm_eps=eps, attn_implementation="eager",
    )
    model = transformers.Dinov2Model(config).eval()
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for name, param in model.named_parameters():
            noise = torch.randn(param.shape, generator=gen) * 0.2
            # LayerNorm weights and LayerScale around 1 keep activations in range; the rest around 0
            param.copy_(noise + 1.0 if param.ndim == 1 and not name.endswith("bias") else noise)
    return model


def old_hf_naming(state_dict: dict) -> dict:
    """transformers-5 names → the released (transformers < 5) attention names."""
    renamed = {}
    for key, value in state_dict.items():
        key = key.replace("attention.q_proj", "attention.attention.query")
        key = key.replace("attention.k_proj", "attention.attention.key")
        key = key.replace("attention.v_proj", "attention.attention.value")
        key = key.replace("attention.o_proj", "attention.output.dense")
        renamed[key] = value
    return renamed


def gaft_from(path, **kwargs):
    return build_backbone("tiny", weights=path, **kwargs).eval()


def assert_parity(model, hf, x):
    with torch.no_grad():
        ref = hf(pixel_values=x).last_hidden_state  # already layernormed
        out = model(x)
        out_attn = model(x, return_attention=True)
    assert (out.cls - ref[:, 0]).abs().max() <= 1e-4
    assert (out.patches - ref[:, 1:]).abs().max() <= 1e-4
    assert (out_attn.patches - ref[:, 1:]).abs().max() <= 1e-4


def test_installed_transformers_uses_proj_naming():
    keys = hf_model().state_dict().keys()
    assert "encoder.layer.0.attention.q_proj.weight" in keys
    assert "encoder.layer.0.attention.o_proj.bias" in keys


@pytest.mark.parametrize("naming", ["v5", "released"])
def test_hf_parity_both_attention_namings(tmp_path, naming):
    hf = hf_model()
    sd = hf.state_dict()
    if naming == "released":
        sd = old_hf_naming(sd)
        assert "encoder.layer.1.attention.attention.value.bias" in sd
    assert detect_format(sd) == "hf"
    save_file({k: v.contiguous() for k, v in sd.items()}, str(tmp_path / "w.safetensors"))
    assert_parity(gaft_from(tmp_path / "w.safetensors"), hf, torch.randn(2, 3, 224, 224))


def test_hf_directory_prefix_eps_and_pos_embed_resize(tmp_path):
    # 518 px checkpoint (37×37 position grid) run at 224: both resample the stored grid at run time
    hf = hf_model(image_size=518, eps=1e-2)
    hf.config.save_pretrained(tmp_path)
    sd = {f"dinov2.{k}": v for k, v in old_hf_naming(hf.state_dict()).items()}
    sd["classifier.weight"] = torch.zeros(2, 64)  # a head beside the backbone is ignored
    torch.save(sd, tmp_path / "pytorch_model.bin")
    model = gaft_from(tmp_path)
    assert model.norm.eps == 1e-2 and model.blocks[1].norm2.eps == 1e-2
    assert model.pos_embed_grid == (37, 37) and model.pos_embed_for(16, 16).shape == (1, 257, 32)
    assert (model.pos_embed_interpolation, model.pos_embed_antialias) == ("size", False)  # as Dinov2Embeddings
    assert_parity(model, hf, torch.randn(2, 3, 224, 224))


def test_hf_features_at_other_sizes(tmp_path):
    # built at 224 from a 518 px checkpoint, run at other sizes: transformers resamples its stored 37×37 grid
    # per input, and so does gaft (not the 16×16 working grid)
    hf = hf_model(image_size=518)
    save_file({k: v.contiguous() for k, v in hf.state_dict().items()}, str(tmp_path / "w.safetensors"))
    model = gaft_from(tmp_path / "w.safetensors")
    for size in ((448, 448), (224, 308)):
        assert_parity(model, hf, torch.randn(1, 3, *size))


def randomised_tiny(seed: int = 0):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RandomInitWarning)
        model = build_backbone("tiny", seed=seed).eval()
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for param in model.parameters():
            param.add_(torch.randn(param.shape, generator=gen) * 0.1)
    return model


def test_release_layout_round_trip(tmp_path):
    model = randomised_tiny()
    assert detect_format(model.state_dict()) == "dinov2"
    torch.save({"model": model.state_dict(), "epoch": 3}, tmp_path / "dinov2_tiny_pretrain.pth")
    loaded = gaft_from(tmp_path / "dinov2_tiny_pretrain.pth")
    x = torch.randn(2, 3, 224, 224)
    with torch.no_grad():
        # the same layout, values and forward in the same process: a rerun, so bit-equal
        torch.testing.assert_close(loaded(x).patches, model(x).patches, atol=0, rtol=0)
        assert torch.equal(loaded.mask_token, model.mask_token)


def test_timm_layout_round_trip(tmp_path):
    model = randomised_tiny(seed=1)
    sd = {k: v for k, v in model.state_dict().items() if k != "mask_token"}
    assert detect_format(sd) == "timm"
    save_file(sd, str(tmp_path / "timm.safetensors"))
    loaded = gaft_from(tmp_path / "timm.safetensors")
    x = torch.randn(1, 3, 224, 224)
    with torch.no_grad():
        # a converted file against the native model: two code paths, so within 1e-5 of the features' scale
        # (the reproducibility contract promises bits only for reruns of one computation)
        ref = model(x).cls
        assert (loaded(x).cls - ref).abs().max() <= 1e-5 * ref.std()


def test_release_pos_embed_from_37x37_grid(tmp_path):
    sd = randomised_tiny().state_dict()
    big = torch.randn(1, 1 + 37 * 37, 32)  # the release's 518 px grid
    sd["pos_embed"] = big
    torch.save(sd, tmp_path / "w.pth")
    model = gaft_from(tmp_path / "w.pth")
    assert model.pos_embed.shape == (1, 1 + 37 * 37, 32) and model.pos_embed_grid == (37, 37)  # stored as given
    working = model.pos_embed_for(*model.grid_size)
    assert working.shape == (1, 257, 32)
    assert torch.equal(working[:, 0], big[:, 0])
    # Meta's plain checkpoints are resized by the release's own offset rule
    assert (model.pos_embed_interpolation, model.pos_embed_antialias) == ("release", False)
    torch.testing.assert_close(working, resize_pos_embed(big, (16, 16), interpolation="release"))
    # the same function on the same values (same process): bit-equal
    assert torch.equal(convert_state_dict(sd, grid_size=(16, 16))["pos_embed"], working)
    by_size = gaft_from(tmp_path / "w.pth", pos_embed_interpolation="size")
    torch.testing.assert_close(by_size.pos_embed_for(16, 16), resize_pos_embed(big, (16, 16)))


def test_missing_file_names_path(tmp_path):
    missing = tmp_path / "nope" / "dinov2_vits14_pretrain.pth"
    with pytest.raises(FileNotFoundError, match="dinov2_vits14_pretrain.pth"):
        gaft_from(missing)


def test_unknown_layout_names_missing_and_unexpected_keys(tmp_path):
    sd = {k.replace("blocks.", "layers."): v for k, v in randomised_tiny().state_dict().items()}
    torch.save(sd, tmp_path / "odd.pth")
    with pytest.raises(WeightsFormatError) as info:
        gaft_from(tmp_path / "odd.pth")
    message = str(info.value)
    assert "odd.pth" in message
    assert "Missing keys" in message and "blocks.0.norm1.weight" in message
    assert "unexpected keys" in message and "layers.0.norm1.weight" in message


def test_shape_mismatch_names_key(tmp_path):
    torch.save(randomised_tiny().state_dict(), tmp_path / "w.pth")
    with pytest.raises(WeightsFormatError, match=r"cls_token has shape \[1, 1, 32\].*expects \[1, 1, 48\]"):
        gaft_from(tmp_path / "w.pth", embed_dim=48)


def test_unknown_file_type(tmp_path):
    path = tmp_path / "w.npz"
    path.write_bytes(b"\0")
    with pytest.raises(WeightsFormatError, match="unknown weights file type '.npz'"):
        gaft_from(path)


def test_hf_directory_without_weights(tmp_path):
    (tmp_path / "config.json").write_text(json.dumps({"model_type": "dinov2"}))
    with pytest.raises(FileNotFoundError, match="neither model.safetensors nor pytorch_model.bin"):
        gaft_from(tmp_path)
