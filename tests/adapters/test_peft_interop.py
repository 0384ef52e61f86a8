"""gaft LoRA ⇄ Hugging Face peft on transformers' Dinov2Model, with the real peft and transformers.

A tiny random ``Dinov2Model`` is the base on both sides: gaft loads its folder through its Hugging Face
weight loader. Features are compared within 1e-4: the two implementations compute attention and the LoRA
updates in other orders (fused vs split qkv, merged scale), so float32 rounding differs, never the values.
"""

from __future__ import annotations

import warnings

import pytest
import torch

transformers = pytest.importorskip("transformers")
peft = pytest.importorskip("peft")

from gaft.adapters import ADAPTERS  # noqa: E402
from gaft.adapters.io import load_adapter, save_adapter  # noqa: E402
from gaft.adapters.peft import PeftInteropError, export_peft, import_peft  # noqa: E402
from gaft.backbone import BackboneConfig  # noqa: E402

SIZE = 28  # 2 x 2 patches of 14 px
TOL = 1e-4  # different operation orders on both sides (see the module docstring)


def _randomise(module: torch.nn.Module, seed: int, scale: float = 0.2) -> None:
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, param in module.named_parameters():
            noise = torch.randn(param.shape, generator=gen) * scale
            param.copy_(noise + 1.0 if param.ndim == 1 and not name.endswith("bias") else noise)


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    """A random Dinov2Model of gaft's ``tiny`` size saved as a Hugging Face folder, and gaft's config of it."""
    folder = tmp_path_factory.mktemp("dinov2_tiny")
    config = transformers.Dinov2Config(hidden_size=32, num_hidden_layers=2, num_attention_heads=2, mlp_ratio=4,
                                       image_size=SIZE, patch_size=14, attn_implementation="eager")
    model = transformers.Dinov2Model(config)
    _randomise(model, 0)
    model.save_pretrained(folder)
    return folder, BackboneConfig(name="tiny", weights=str(folder), img_size=SIZE)


def hf_features(folder, peft_folder, x):
    model = transformers.Dinov2Model.from_pretrained(folder, attn_implementation="eager")
    if peft_folder is not None:
        model = peft.PeftModel.from_pretrained(model, str(peft_folder))
    with torch.no_grad():
        return model.eval()(pixel_values=x).last_hidden_state  # [B, 1 + P, D], final-normed


def gaft_features(backbone_module, x):
    with torch.no_grad():
        out = backbone_module.eval()(x)
    return torch.cat([out.cls[:, None], out.patches], dim=1)


def test_an_exported_adapter_gives_gafts_features_in_peft_and_imports_back(base, tmp_path):
    from gaft.cli import main

    folder, cfg = base
    adapter = ADAPTERS.build({"name": "lora_qkv_mlp", "init_args": {"r": 4, "alpha": 0.5}}).inject(cfg.build())
    gen = torch.Generator().manual_seed(2)
    with torch.no_grad():
        for layer in adapter.layers.values():
            layer.lora_B.copy_(torch.randn(layer.lora_B.shape, generator=gen) * 0.3)
    path = save_adapter(tmp_path / "a.safetensors", adapter, cfg)
    x = torch.randn(2, 3, SIZE, SIZE, generator=gen)
    ours = gaft_features(adapter.backbone, x)
    plain = hf_features(folder, None, x)
    assert (ours - plain).abs().max() > 1e-2  # the adapter changes the features: the comparison means something

    assert main(["adapters", "export-peft", str(path), "--out", str(tmp_path / "peft")]) == 0
    config = (tmp_path / "peft" / "adapter_config.json").read_text()
    assert '"lora_alpha": 2.0' in config and "encoder.layer.1.attention.v_proj" in config
    assert (hf_features(folder, tmp_path / "peft", x) - ours).abs().max() <= TOL

    back = import_peft(tmp_path / "peft", tmp_path / "back.safetensors", cfg)
    again = load_adapter(back, cfg)
    assert again.r == 4  # query/key/value share A: the fused LoRA keeps the rank
    assert (gaft_features(again.backbone, x) - ours).abs().max() <= 1e-5  # same rank, same code path

    # the names of transformers < 5 (attention.attention.query ...) import to the same adapter
    export_peft(path, tmp_path / "old", naming="query")
    assert "encoder.layer.0.attention.attention.query" in (tmp_path / "old" / "adapter_config.json").read_text()
    old = load_adapter(import_peft(tmp_path / "old", tmp_path / "old.safetensors", cfg), cfg)
    assert all(torch.equal(old.state_dict()[k], v) for k, v in again.state_dict().items())


def test_a_peft_lora_made_by_peft_imports_exactly(base, tmp_path):
    """peft's usual LoRA on query and value only, rank 2, alpha 3: a block-diagonal fused qkv LoRA in gaft."""
    folder, cfg = base
    model = transformers.Dinov2Model.from_pretrained(folder, attn_implementation="eager")
    lora = peft.LoraConfig(r=2, lora_alpha=3, target_modules=["q_proj", "v_proj", "fc2"])
    tuned = peft.get_peft_model(model, lora)
    gen = torch.Generator().manual_seed(3)
    with torch.no_grad():
        for name, param in tuned.named_parameters():
            if "lora_B" in name:
                param.copy_(torch.randn(param.shape, generator=gen) * 0.3)
    tuned.save_pretrained(tmp_path / "peft")
    x = torch.randn(2, 3, SIZE, SIZE, generator=gen)
    theirs = hf_features(folder, tmp_path / "peft", x)
    from gaft.cli import main

    assert main(["adapters", "import-peft", str(tmp_path / "peft"), "--out", str(tmp_path / "mine.safetensors"),
                 "--backbone.name", "tiny", "--backbone.weights", str(folder), "--backbone.img_size", str(SIZE)]) == 0
    adapter = load_adapter(tmp_path / "mine.safetensors", cfg)
    assert adapter.r == 4 and sorted(adapter.targets) == ["attn.qkv", "mlp.fc2"]  # q and v: 2 + 2
    assert (gaft_features(adapter.backbone, x) - theirs).abs().max() <= TOL


def test_adapters_without_a_peft_form_are_refused(base, tmp_path):
    _, cfg = base
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        vpt = ADAPTERS.build("vpt_deep").inject(cfg.build())
    path = save_adapter(tmp_path / "vpt.safetensors", vpt, cfg)
    with pytest.raises(PeftInteropError, match="adapter 'vpt_deep' has no peft form"):
        export_peft(path, tmp_path / "out")
    assert not (tmp_path / "out").exists()
    (tmp_path / "ia3").mkdir()
    (tmp_path / "ia3" / "adapter_config.json").write_text('{"peft_type": "IA3"}')
    (tmp_path / "ia3" / "adapter_model.safetensors").write_bytes(b"")
    with pytest.raises(PeftInteropError, match="peft_type 'IA3'; only LoRA folders"):
        import_peft(tmp_path / "ia3", tmp_path / "x.safetensors", cfg)
