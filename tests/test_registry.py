import sys
import textwrap

import pytest

from gaft.registry import Registry, RegistryError


def test_register_and_build():
    reg = Registry("widget", "gaft.test_widgets")

    @reg.register("box")
    class Box:
        def __init__(self, side: int = 1) -> None:
            self.side = side

    assert reg.names() == ["box"]
    assert reg.build("box", side=3).side == 3
    assert reg.build({"name": "box", "init_args": {"side": 4}}).side == 4
    built = reg.build({"class_path": "collections.OrderedDict", "init_args": {}})
    assert type(built).__name__ == "OrderedDict"


def test_unknown_name_lists_known_names():
    reg = Registry("widget", "gaft.test_widgets")
    reg.add("alpha", dict)
    reg.add("beta", dict)
    with pytest.raises(RegistryError, match=r"unknown widget 'gamma'; known widgets: alpha, beta"):
        reg.get("gamma")


def test_bad_spec_names_the_key():
    reg = Registry("widget", "gaft.test_widgets")
    reg.add("alpha", dict)
    with pytest.raises(RegistryError, match="unknown key"):
        reg.build({"name": "alpha", "args": {}})
    with pytest.raises(RegistryError, match="needs 'name' or 'class_path'"):
        reg.build({"init_args": {}})


def test_duplicate_registration_refused():
    reg = Registry("widget", "gaft.test_widgets")
    reg.add("alpha", dict)
    with pytest.raises(RegistryError, match="already registered"):
        reg.add("alpha", list)


def make_plugin(tmp_path, group: str, name: str, module: str, source: str) -> None:
    """Write a minimal installed distribution (module + dist-info with entry points)."""
    (tmp_path / f"{module}.py").write_text(textwrap.dedent(source))
    info = tmp_path / f"{module}-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {module}\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(f"[{group}]\n{name} = {module}:Plugin\n")


def test_entry_point_plugin_discovered(tmp_path, monkeypatch):
    make_plugin(
        tmp_path, "gaft.test_widgets", "shiny", "gaft_widget_plugin",
        """
        class Plugin:
            def __init__(self, gain: float = 1.0):
                self.gain = gain
        """,
    )
    reg = Registry("widget", "gaft.test_widgets")
    assert "shiny" not in reg
    monkeypatch.syspath_prepend(str(tmp_path))
    assert "shiny" in reg
    assert reg.build({"name": "shiny", "init_args": {"gain": 2.5}}).gain == 2.5
    assert reg.origin("shiny") == "plugin gaft_widget_plugin"
    sys.modules.pop("gaft_widget_plugin", None)
