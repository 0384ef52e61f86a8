"""A third-party adapter through the ``gaft.adapters`` entry-point group."""

import argparse
import sys
import textwrap
import warnings

import pytest
import torch
import yaml

from gaft.adapters import ADAPTERS
from gaft.backbone import RandomInitWarning, build_backbone
from gaft.commands import adapters as adapters_command
from gaft.registry import RegistryError

PLUGIN = """
from gaft.adapters.lora import LoRAAdapter


class Plugin(LoRAAdapter):
    '''LoRA on the attention output projection only.'''

    def __init__(self, r: int = 4, alpha: float = 1.0):
        super().__init__(targets=("attn.proj",), r=r, alpha=alpha)
"""


@pytest.fixture
def plugin(tmp_path, monkeypatch):
    """Install ``lora_proj`` from a temporary distribution; the global registry is restored afterwards."""
    module = "gaft_adapter_plugin"
    (tmp_path / f"{module}.py").write_text(textwrap.dedent(PLUGIN))
    info = tmp_path / f"{module}-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {module}\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(f"[gaft.adapters]\nlora_proj = {module}:Plugin\n")
    ADAPTERS.names()  # built-ins registered before the snapshot
    monkeypatch.setattr(ADAPTERS, "_entries", dict(ADAPTERS._entries))
    monkeypatch.setattr(ADAPTERS, "_origin", dict(ADAPTERS._origin))
    monkeypatch.setattr(ADAPTERS, "_scanned_entry_points", set(ADAPTERS._scanned_entry_points))
    monkeypatch.syspath_prepend(str(tmp_path))
    yield "lora_proj"
    sys.modules.pop(module, None)


def test_plugin_is_listed_built_and_injected(plugin, capsys):
    assert plugin in ADAPTERS.names()
    assert ADAPTERS.origin(plugin) == "plugin gaft_adapter_plugin"

    adapters_command.run(argparse.Namespace(backbone="dinov2_vits14", img_size=224))
    out = capsys.readouterr().out
    line = next(line for line in out.splitlines() if line.strip().startswith(plugin))
    assert "36,864" in line and "0.04M" in line and "plugin gaft_adapter_plugin" in line  # 12·4·(384+384)
    assert "2,064,384" in out

    spec = yaml.safe_load("name: lora_proj\ninit_args:\n  r: 2\n")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RandomInitWarning)
        backbone = build_backbone("tiny")
    adapter = ADAPTERS.build(spec).inject(backbone)
    assert adapter.num_parameters() == 2 * 2 * (32 + 32)
    assert adapter.config() == {"name": "lora_proj", "init_args": {"r": 2, "alpha": 1.0}}
    assert sorted(adapter.layers) == ["blocks.0.attn.proj", "blocks.1.attn.proj"]
    out = backbone(torch.randn(1, 3, 28, 28))
    assert out.cls.shape == (1, 32)


def test_unknown_adapter_lists_known_names():
    with pytest.raises(RegistryError, match=r"unknown adapter 'lora_xyz'; known adapters: adaptformer, lora_qkv, "):
        ADAPTERS.build(yaml.safe_load("name: lora_xyz"))


def test_command_lists_builtins(capsys):
    from gaft.cli import main

    assert main(["adapters"]) == 0
    out = capsys.readouterr().out
    for name, count, millions in [
        ("lora_qkv", "589,824", "0.59M"),
        ("lora_qkv_mlp", "2,064,384", "2.06M"),
        ("vpt_deep", "46,080", "0.05M"),
        ("adaptformer", "595,200", "0.60M"),
    ]:
        line = next(line for line in out.splitlines() if line.split()[:1] == [name])
        assert count in line and millions in line and line.rstrip().endswith("gaft")
