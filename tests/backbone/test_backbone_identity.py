"""One backbone identity: the record shapes on disk stay as written before, one hash, presets in the registry."""

import hashlib
import json
import warnings

import pytest
import torch

from gaft.adapters.io import backbone_record
from gaft.backbone import BACKBONES, PRESETS, BackboneConfig, BackboneIdentity, RandomInitWarning, backbone_sha256
from gaft.registry import Registry, RegistryError


def random_hash(**fields) -> str:
    base = {"name": "tiny", "weights": None, "img_size": 224, "depth": None, "embed_dim": None, "num_heads": None,
            "seed": 0, **fields}
    return hashlib.sha256(json.dumps({"random_init": base}, sort_keys=True).encode()).hexdigest()


def test_records_keep_the_shapes_files_hold():
    config = BackboneConfig(name="tiny", depth=1)
    sha = random_hash(depth=1)
    identity = config.identity()
    # adapter files, Stage 1 evidence, probe files, bundle provenance
    assert identity.record() == backbone_record(config) == {
        "name": "tiny", "weights": None, "weights_sha256": sha,
        "architecture": {"patch_size": 14, "embed_dim": 32, "depth": 1, "num_heads": 2, "img_size": 224}}
    # the feature cache's key
    assert identity.cache_key() == {"name": "tiny", "weights_sha256": sha, "img_size": 224, "depth": 1,
                                    "embed_dim": 32, "num_heads": 2}
    assert identity.summary() == {"name": "tiny", "weights_sha256": sha}
    for shape in (identity.record(), identity.cache_key(), identity.summary()):
        back = BackboneIdentity.from_record(shape)
        assert (back.name, back.weights_sha256, back.random_init) == ("tiny", sha, True)
    assert BackboneIdentity.from_record(identity.record()) == identity


def test_a_weights_file_names_its_file_hash_and_resize_rule(tmp_path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RandomInitWarning)
        state = BackboneConfig(name="tiny").build().state_dict()
    path = tmp_path / "dinov2_tiny_pretrain.pth"
    torch.save(state, path)
    config = BackboneConfig(name="tiny", weights=str(path))
    sha = hashlib.sha256(path.read_bytes()).hexdigest()
    assert config.weights_hash() == backbone_sha256(config) == sha
    built = config.build()
    identity = config.identity(backbone=built)
    assert identity.record()["weights"] == "dinov2_tiny_pretrain.pth" and not identity.random_init
    assert identity.cache_key()["pos_embed"] == {"interpolation": "release", "antialias": False}
    assert BackboneIdentity.from_record(identity.cache_key()).pos_embed == ("release", False)
    assert identity.record() == backbone_record(config, sha)  # the adapter record has no resize rule


def test_offline_is_how_weights_are_found_not_what_they_are():
    assert "offline" not in BackboneConfig(offline=True).fields()
    assert BackboneConfig(name="tiny", offline=True).weights_hash() == random_hash()
    assert BackboneConfig(name="tiny", offline=True).identity() == BackboneConfig(name="tiny").identity()


def test_presets_live_in_the_registry():
    assert isinstance(BACKBONES, Registry)
    assert BACKBONES.build("dinov2_vits14", depth=1) == {"patch_size": 14, "embed_dim": 384, "depth": 1,
                                                        "num_heads": 6}
    assert PRESETS["dinov2_vits14_reg"]["num_register_tokens"] == 4
    assert {"dinov2_vits14", "dinov2_vitl14_reg", "tiny", "tiny_reg"} <= set(PRESETS)
    PRESETS["tiny"]["depth"] = 99  # a copy: the preset is untouched
    assert PRESETS["tiny"]["depth"] == 2
    assert "vit_huge" not in PRESETS
    with pytest.raises(KeyError):
        PRESETS["vit_huge"]
    with pytest.raises(RegistryError, match="unknown backbone 'vit_huge'; known backbones: .*tiny"):
        BACKBONES.get("vit_huge")
