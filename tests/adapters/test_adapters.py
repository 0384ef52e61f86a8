"""Adapters: parameter counts, freezing, disabling, merging, VPT prompts, state and config."""

import math
import warnings

import pytest
import torch

from gaft.adapters import ADAPTERS, AdaptFormer, LoRALinear, LoRAQKV, VPTDeep
from gaft.backbone import RandomInitWarning, attention_rollout, build_backbone

BUILTINS = ["adaptformer", "lora_qkv", "lora_qkv_mlp", "vpt_deep"]


def tiny(seed: int = 0):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RandomInitWarning)
        return build_backbone("tiny", seed=seed).eval()


def perturb(adapter, seed: int = 0, scale: float = 0.5) -> None:
    """Move adapter parameters away from their init (fresh LoRA/AdaptFormer are exact no-ops)."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for param in adapter.parameters():
            param.add_(torch.randn(param.shape, generator=gen) * scale)


@pytest.fixture
def images():
    return torch.randn(2, 3, 224, 224, generator=torch.Generator().manual_seed(1))


@pytest.mark.parametrize(
    "name, count",
    [("lora_qkv", 589_824), ("lora_qkv_mlp", 2_064_384), ("vpt_deep", 46_080), ("adaptformer", 595_200)],
)
def test_exact_parameter_counts_on_vits14(name, count):
    backbone = build_backbone("dinov2_vits14", device="meta")
    adapter = ADAPTERS.build(name).inject(backbone)
    assert adapter.num_parameters() == count
    trainable = {n for n, p in backbone.named_parameters() if p.requires_grad}
    assert trainable == {n for n, _ in adapter.named_parameters()}
    assert sum(p.numel() for p in backbone.parameters() if p.requires_grad) == count


def test_config_values_change_counts():
    meta = lambda: build_backbone("dinov2_vits14", device="meta")  # noqa: E731
    assert ADAPTERS.build("lora_qkv", r=8).inject(meta()).num_parameters() == 12 * 8 * (384 + 1152)
    assert ADAPTERS.build("vpt_deep", num_prompts=50).inject(meta()).num_parameters() == 12 * 50 * 384
    assert AdaptFormer(bottleneck=16).inject(meta()).num_parameters() == 12 * (384 * 16 + 16 + 16 * 384 + 384)
    targets = ["attn.qkv", "attn.proj"]
    assert ADAPTERS.build("lora_qkv", targets=targets).inject(meta()).num_parameters() == 12 * 32 * (1536 + 768)


def test_lora_init_and_scaling():
    backbone = tiny()
    adapter = LoRAQKV(r=4, alpha=2.0, alpha_mode="ratio").inject(backbone)
    layer = adapter.layers["blocks.0.attn.qkv"]
    assert isinstance(layer, LoRALinear) and layer.scaling == 0.5
    assert torch.count_nonzero(layer.lora_B) == 0
    bound = 1.0 / math.sqrt(32)  # kaiming_uniform(a=√5) on [r, in] gives U(-1/√in, 1/√in)
    assert layer.lora_A.abs().max() <= bound and layer.lora_A.abs().max() > 0.5 * bound
    assert LoRAQKV().inject(tiny()).layers["blocks.1.attn.qkv"].scaling == 0.5
    with pytest.raises(ValueError, match="alpha_mode must be one of absolute, ratio"):
        LoRAQKV(alpha_mode="peft")


def test_vpt_init_bound():
    adapter = VPTDeep().inject(tiny())
    bound = math.sqrt(6.0 / (3 * 14 * 14 + 32))
    prompts = adapter.layers["prompt_provider"].prompts
    assert prompts.shape == (2, 10, 32)
    assert prompts.abs().max() <= bound and prompts.abs().max() > 0.8 * bound


@pytest.mark.parametrize("name", BUILTINS)
def test_disabled_is_bare_backbone(name, images):
    backbone = tiny()
    with torch.no_grad():
        bare = backbone(images, return_attention=True)
    adapter = ADAPTERS.build(name).inject(backbone)
    perturb(adapter)
    with torch.no_grad():
        adapted = backbone(images)
        with adapter.disabled():
            assert not adapter.is_enabled
            off = backbone(images, return_attention=True)
    assert adapter.is_enabled
    assert not torch.allclose(adapted.cls, bare.cls, atol=1e-4)
    assert torch.equal(off.cls, bare.cls) and torch.equal(off.patches, bare.patches)
    assert off.num_prefix_tokens == 1
    assert all(torch.equal(a, b) for a, b in zip(off.attentions, bare.attentions))


@pytest.mark.parametrize("name", ["lora_qkv", "lora_qkv_mlp", "adaptformer"])
def test_fresh_adapter_equals_frozen(name, images):
    backbone = tiny()
    with torch.no_grad():
        bare = backbone(images)
        ADAPTERS.build(name).inject(backbone)
        fresh = backbone(images)
    torch.testing.assert_close(fresh.cls, bare.cls, atol=1e-6, rtol=0)
    torch.testing.assert_close(fresh.patches, bare.patches, atol=1e-6, rtol=0)


def test_merged_lora_equals_unmerged(images):
    backbone = tiny()
    with torch.no_grad():
        bare = backbone(images).patches
    base_weight = backbone.blocks[0].mlp.fc1.weight.detach().clone()
    adapter = ADAPTERS.build("lora_qkv_mlp").inject(backbone)
    perturb(adapter, scale=0.2)
    with torch.no_grad():
        unmerged = backbone(images).patches
        adapter.merge()
        assert adapter.merged
        assert not torch.allclose(backbone.blocks[0].mlp.fc1.base_layer.weight, base_weight)
        merged = backbone(images).patches
        with adapter.disabled():
            merged_off = backbone(images).patches
        adapter.unmerge()
    torch.testing.assert_close(merged, unmerged, atol=1e-5, rtol=0)
    torch.testing.assert_close(merged_off, bare, atol=1e-5, rtol=0)
    torch.testing.assert_close(backbone.blocks[0].mlp.fc1.base_layer.weight, base_weight, atol=1e-6, rtol=0)


def test_merge_and_remove_gives_plain_backbone(images):
    backbone = tiny()
    adapter = LoRAQKV().inject(backbone)
    perturb(adapter, scale=0.2)
    with torch.no_grad():
        adapted = backbone(images).cls
    adapter.merge()
    plain = adapter.remove()
    assert type(plain.blocks[0].attn.qkv) is torch.nn.Linear
    assert set(plain.state_dict()) == set(tiny().state_dict())
    with torch.no_grad():
        torch.testing.assert_close(plain(images).cls, adapted, atol=1e-5, rtol=0)


def test_vpt_changes_outputs_and_prompts_learn(images):
    backbone = tiny()
    with torch.no_grad():
        bare = backbone(images)
    adapter = VPTDeep(num_prompts=3).inject(backbone)
    out = backbone(images, return_attention=True)
    assert out.num_prefix_tokens == 4 and out.patches.shape == (2, 256, 32)
    assert out.attentions[0].shape == (2, 260, 260)
    assert not torch.allclose(out.cls, bare.cls, atol=1e-4)
    _, R = attention_rollout(out.attentions, out.num_prefix_tokens, backbone.grid_size)
    (R.square().mean() + out.cls.square().mean()).backward()
    prompts = adapter.layers["prompt_provider"].prompts
    assert prompts.grad is not None
    assert (prompts.grad.abs().sum(dim=(1, 2)) > 0).all()  # every block's prompts get a gradient
    assert all(p.grad is None for n, p in backbone.named_parameters() if n != "prompt_provider.prompts")


def test_adaptformer_trains_through_ls2(images):
    backbone = tiny()
    adapter = AdaptFormer().inject(backbone)
    backbone(images).cls.square().sum().backward()
    up = adapter.layers["blocks.1.mlp"].up
    assert up.weight.grad.abs().sum() > 0  # up starts at zero, so only its own gradient moves it
    assert adapter.layers["blocks.1.mlp"].down.weight.grad.abs().sum() == 0  # ... while up is zero


def test_state_dict_round_trip(images):
    source_backbone = tiny()
    source = ADAPTERS.build("lora_qkv_mlp", r=4).inject(source_backbone)
    perturb(source)
    state = source.state_dict()
    assert "blocks.0.attn.qkv.lora_A" in state and "blocks.1.mlp.fc2.lora_B" in state
    assert all(key in dict(source_backbone.named_parameters()) for key in state)
    target_backbone = tiny()
    target = ADAPTERS.build(source.config()).inject(target_backbone)
    target.load_state_dict(state)
    with torch.no_grad():
        torch.testing.assert_close(target_backbone(images).cls, source_backbone(images).cls)
    with pytest.raises(KeyError, match="missing .*blocks.0.attn.qkv.lora_A"):
        target.load_state_dict({k: v for k, v in state.items() if k != "blocks.0.attn.qkv.lora_A"})
    with pytest.raises(ValueError, match="shape"):
        target.load_state_dict({**state, "blocks.0.attn.qkv.lora_A": torch.zeros(2, 2)})


def test_config_round_trip():
    adapter = ADAPTERS.build({"name": "lora_qkv", "init_args": {"r": 8, "alpha_mode": "ratio"}})
    config = adapter.config()
    assert config == {
        "name": "lora_qkv",
        "init_args": {"r": 8, "alpha": 0.5, "alpha_mode": "ratio", "targets": ["attn.qkv"]},
    }
    assert ADAPTERS.build(config).config() == config
    assert VPTDeep(4).config() == {"name": "vpt_deep", "init_args": {"num_prompts": 4}}


def test_lifecycle_errors():
    adapter = LoRAQKV()
    with pytest.raises(RuntimeError, match="not injected yet"):
        adapter.num_parameters()
    backbone = tiny()
    adapter.inject(backbone)
    with pytest.raises(RuntimeError, match="already injected"):
        adapter.inject(tiny())
    with pytest.raises(ValueError, match="matches no Linear"):
        LoRAQKV().inject(backbone)  # qkv is already wrapped
    with pytest.raises(ValueError, match=r"target 'attn.query' matches no Linear.*attn\.qkv"):
        LoRAQKV(targets=["attn.query"]).inject(tiny())
    VPTDeep().inject(backbone)
    with pytest.raises(RuntimeError, match="already has a prompt provider"):
        VPTDeep().inject(backbone)


def test_adapters_move_with_the_backbone():
    backbone = tiny()
    adapter = AdaptFormer().inject(backbone)
    backbone.to(torch.float64)
    assert all(p.dtype == torch.float64 for p in adapter.parameters())
    out = backbone(torch.randn(1, 3, 28, 28, dtype=torch.float64))
    assert out.cls.dtype == torch.float64


@pytest.mark.parametrize(("name", "mergeable"), [("lora_qkv", True), ("lora_qkv_mlp", True), ("vpt_deep", False),
                                                 ("adaptformer", False)])
def test_merging_is_part_of_the_adapter_contract(name, mergeable):
    """Export asks ``mergeable`` instead of the class: LoRA folds into the weights, prompts and bottlenecks cannot."""
    adapter = ADAPTERS.build(name)
    assert adapter.mergeable is mergeable
    if not mergeable:
        with pytest.raises(NotImplementedError, match="not mergeable"):
            adapter.merge()
