"""One registry class for every kind of plugin (adapters, priors, backbones).

A registry is a dict and a decorator (as in timm): ``@ADAPTERS.register("lora_qkv")`` records a
class or factory by name, ``ADAPTERS.get(name)`` looks it up and fails with the list of known names.
Each registry lives in the package of what it holds, and that package's ``__init__`` imports its
built-ins, which register themselves (``gaft.adapters.ADAPTERS``, ``gaft.priors.PRIORS``,
``gaft.backbone.presets.BACKBONES``): importing the registry is importing its built-ins, a plain import
that the layer test sees. Third-party plugins declare entry points in the registry's group
(``gaft.adapters``, ``gaft.priors``, ...); they are discovered on first use and whenever a name is not found.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from importlib.metadata import entry_points
from typing import Any

from gaft.errors import UserError


class RegistryError(UserError, KeyError):
    """Unknown name or malformed spec; the message lists what is known."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0])


class Registry:
    """Name → class or factory, filled by decorator (built-ins) and entry points (plugins).

    Args:
        kind: singular noun used in messages ("adapter").
        group: entry-point group of third-party plugins ("gaft.adapters").
    """

    def __init__(self, kind: str, group: str) -> None:
        self.kind = kind
        self.group = group
        self._entries: dict[str, Callable[..., Any]] = {}
        self._origin: dict[str, str] = {}
        self._scanned_entry_points: set[str] = set()

    # registration -------------------------------------------------------------------------
    def register(self, name: str | None = None, *, override: bool = False) -> Callable:
        """Decorator recording ``obj`` under ``name`` (default: its ``__name__``)."""

        def decorator(obj: Callable[..., Any]) -> Callable[..., Any]:
            self.add(name or obj.__name__, obj, override=override)
            return obj

        return decorator

    def add(self, name: str, obj: Callable[..., Any], *, override: bool = False, origin: str = "gaft") -> None:
        if name in self._entries and self._entries[name] is not obj and not override:
            raise RegistryError(f"{self.kind} {name!r} is already registered (by {self._origin[name]})")
        self._entries[name] = obj
        self._origin[name] = origin

    # discovery ----------------------------------------------------------------------------
    def refresh(self) -> None:
        """Scan the entry-point group again (after ``sys.path`` changed)."""
        for ep in entry_points(group=self.group):
            key = f"{ep.name}={ep.value}"
            if key in self._scanned_entry_points:
                continue
            self._scanned_entry_points.add(key)
            if ep.name in self._entries:
                continue  # a built-in or an earlier plugin keeps its name
            try:
                obj = ep.load()
            except Exception as exc:  # a broken plugin must not break gaft
                raise RegistryError(
                    f"plugin {self.kind} {ep.name!r} from entry point {ep.value!r} "
                    f"(group {self.group}) failed to import: {exc}"
                ) from exc
            dist = getattr(ep, "dist", None)
            self.add(ep.name, obj, origin=f"plugin {dist.name if dist else ep.value}")

    # lookup -------------------------------------------------------------------------------
    def names(self) -> list[str]:
        self.refresh()
        return sorted(self._entries)

    def origin(self, name: str) -> str:
        self.get(name)
        return self._origin[name]

    def __contains__(self, name: str) -> bool:
        if name not in self._entries:
            self.refresh()
        return name in self._entries

    def get(self, name: str) -> Callable[..., Any]:
        if name not in self:
            known = ", ".join(self.names()) or "none"
            raise RegistryError(f"unknown {self.kind} {name!r}; known {self.kind}s: {known}")
        return self._entries[name]

    def build(self, spec: str | Mapping[str, Any], **overrides: Any) -> Any:
        """Build from a name or a config mapping.

        ``spec`` is a registered name, or a mapping ``{"name": ..., "init_args": {...}}`` or
        ``{"class_path": "pkg.module.Class", "init_args": {...}}`` (a class path need not be
        registered). ``overrides`` update ``init_args``.
        """
        if isinstance(spec, str):
            return self.get(spec)(**overrides)
        if not isinstance(spec, Mapping):
            raise RegistryError(f"{self.kind} spec must be a name or a mapping, got {type(spec).__name__}")
        unknown = set(spec) - {"name", "class_path", "init_args"}
        if unknown:
            raise RegistryError(
                f"{self.kind} spec has unknown key(s) {sorted(unknown)}; expected 'name' or "
                "'class_path', and optional 'init_args'"
            )
        kwargs = dict(spec.get("init_args") or {})
        kwargs.update(overrides)
        if "name" in spec and "class_path" in spec:
            raise RegistryError(f"{self.kind} spec gives both 'name' and 'class_path'; give one")
        if "name" in spec:
            return self.get(spec["name"])(**kwargs)
        if "class_path" in spec:
            return import_object(spec["class_path"])(**kwargs)
        raise RegistryError(f"{self.kind} spec needs 'name' or 'class_path', got keys {sorted(spec)}")


def import_object(path: str) -> Any:
    """Import ``pkg.module.Name`` (or ``pkg.module:Name``)."""
    module_name, sep, attr = path.replace(":", ".").rpartition(".")
    if not sep:
        raise RegistryError(f"class_path {path!r} must be a dotted path 'package.module.Name'")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise RegistryError(f"class_path {path!r}: cannot import module {module_name!r}: {exc}") from exc
    try:
        return getattr(module, attr)
    except AttributeError as exc:
        raise RegistryError(f"class_path {path!r}: module {module_name!r} has no {attr!r}") from exc

