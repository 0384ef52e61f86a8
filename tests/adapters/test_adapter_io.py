import json

import pytest
import torch

from gaft.adapters import LoRAQKV, LoRAQKVMLP
from gaft.adapters.io import AdapterMismatchError, load_adapter, read_adapter_record, save_adapter
from gaft.backbone import BackboneConfig

pytestmark = pytest.mark.filterwarnings("ignore::gaft.backbone.RandomInitWarning")


def _trained(config: BackboneConfig, adapter):
    adapter.inject(config.build())
    torch.manual_seed(1)
    with torch.no_grad():
        for param in adapter.parameters():
            param.normal_()  # B = 0 at init; make the update visible
    return adapter


def test_round_trip_gives_the_same_model(tmp_path):
    config = BackboneConfig(name="tiny")
    adapter = _trained(config, LoRAQKVMLP(r=4))
    path = save_adapter(tmp_path / "a.safetensors", adapter, config, training={"global_step": 7})
    record = json.loads((tmp_path / "a.json").read_text())
    assert record["adapter"] == {"name": "lora_qkv_mlp", "init_args": {"r": 4, "alpha": 0.5, "alpha_mode": "absolute",
                                                                      "targets": ["attn.qkv", "mlp.fc1", "mlp.fc2"]}}
    assert record["backbone"]["name"] == "tiny" and record["backbone"]["weights_sha256"] == config.weights_hash()
    assert record["backbone"]["architecture"]["embed_dim"] == 32 and record["training"]["global_step"] == 7
    assert record["num_parameters"] == adapter.num_parameters()

    loaded = load_adapter(path, BackboneConfig(name="tiny"), {"name": "lora_qkv_mlp", "init_args": {"r": 4}})
    x = torch.randn(2, 3, 224, 224)
    with torch.no_grad():
        expected, got = adapter.backbone(x).cls, loaded.backbone(x).cls
        with loaded.disabled():
            frozen = loaded.backbone(x).cls
    assert torch.allclose(expected, got, atol=1e-6)
    assert not torch.allclose(frozen, got, atol=1e-3)  # the adapter is really in there

    (tmp_path / "a.json").unlink()  # the safetensors header carries the same record
    assert read_adapter_record(path)["adapter"]["name"] == "lora_qkv_mlp"
    load_adapter(path, BackboneConfig(name="tiny"))


def test_mismatched_backbone_is_refused_with_what_differs(tmp_path):
    config = BackboneConfig(name="tiny")
    path = save_adapter(tmp_path / "a.safetensors", _trained(config, LoRAQKV(r=4)), config)
    with pytest.raises(AdapterMismatchError, match=r"architecture\.depth: 2 in the file, 3 here"):
        load_adapter(path, BackboneConfig(name="tiny", depth=3))
    with pytest.raises(AdapterMismatchError, match=r"backbone\.weights_sha256"):
        load_adapter(path, BackboneConfig(name="tiny", seed=5))  # another random backbone
    with pytest.raises(AdapterMismatchError, match=r"backbone\.name: 'tiny' in the file, 'dinov2_vits14' here"):
        load_adapter(path, BackboneConfig(name="dinov2_vits14"))


def test_weights_file_hash_is_checked(tmp_path):
    weights = tmp_path / "tiny.pth"
    torch.save(BackboneConfig(name="tiny").build().state_dict(), weights)
    config = BackboneConfig(name="tiny", weights=str(weights))
    path = save_adapter(tmp_path / "a.safetensors", _trained(config, LoRAQKV(r=2)), config)
    assert read_adapter_record(path)["backbone"]["weights"] == "tiny.pth"
    load_adapter(path, config)
    state = torch.load(weights)
    state["norm.weight"] += 1.0  # other weights under the same name
    torch.save(state, weights)
    with pytest.raises(AdapterMismatchError, match="weights_sha256"):
        load_adapter(path, config)
    load_adapter(path, config, check_weights=False)  # on purpose only


def test_mismatched_adapter_config_is_refused(tmp_path):
    config = BackboneConfig(name="tiny")
    path = save_adapter(tmp_path / "a.safetensors", _trained(config, LoRAQKV(r=4)), config)
    with pytest.raises(AdapterMismatchError, match=r"adapter\.init_args\.r: 4 in the file, 8 here"):
        load_adapter(path, config, {"name": "lora_qkv", "init_args": {"r": 8}})
    with pytest.raises(AdapterMismatchError, match=r"adapter\.name: 'lora_qkv' in the file, 'lora_qkv_mlp' here"):
        load_adapter(path, config, LoRAQKVMLP(r=4))
    # a class path naming the registered class is the same adapter
    load_adapter(path, config, {"class_path": "gaft.adapters.lora_qkv.LoRAQKV", "init_args": {"r": 4}})


def test_parameters_that_do_not_fit_are_named(tmp_path):
    from safetensors.torch import load_file, save_file

    config = BackboneConfig(name="tiny")
    path = save_adapter(tmp_path / "a.safetensors", _trained(config, LoRAQKV(r=4)), config)
    tensors = load_file(path)
    key = sorted(tensors)[0]
    tensors[key] = torch.zeros(5, 5)
    save_file(tensors, path)  # header record gone, JSON beside it still says lora_qkv r=4
    with pytest.raises(AdapterMismatchError, match=rf"{key}: \[5, 5\] in the file"):
        load_adapter(path, config)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_adapter(tmp_path / "missing.safetensors", config)
