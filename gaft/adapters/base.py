"""The common adapter controller (docs/method.md §7), peft style.

An :class:`Adapter` is a plain Python object, not an ``nn.Module``. ``inject(backbone)`` asks the
subclass for its layers (:meth:`Adapter.build_layers`: module path → new module), puts each into the
backbone with ``setattr`` on the parent, freezes every backbone parameter and leaves only adapter
parameters trainable. The layers live inside the backbone, so ``backbone.to(device)`` and checkpoints
carry them; the controller keeps references to switch them on and off and to read their parameters.

Disabling is in place (:meth:`Adapter.disabled`), so the frozen reference is the same module with its
adapters off, never a second copy of the backbone. An adapter whose update is a change of the frozen weights
says so with ``mergeable = True`` and implements :meth:`Adapter.merge` (LoRA); export asks the contract, not
the class.

One spec form is written: :meth:`Adapter.config`, ``{"name": "lora_qkv", "init_args": ...}`` for a
registered adapter (``class_path`` for one that is not), in adapter files, bundles and Lightning
hyperparameters alike. :meth:`gaft.registry.Registry.build` reads it, and the ``class_path`` form a config
file gives.
"""

from __future__ import annotations

import inspect
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from typing import Any, NotRequired, TypedDict

import torch
from torch import Tensor, nn

from gaft.adapters.registry import ADAPTERS


class AdapterLayer(nn.Module):
    """A module an adapter places in the backbone.

    A wrapper keeps the module it replaces as ``base_layer`` (frozen); everything else it owns is
    adapter state. ``enabled`` switches the adapter's contribution off without removing it.
    """

    enabled: bool = True

    def adapter_named_parameters(self) -> Iterator[tuple[str, nn.Parameter]]:
        for name, param in self.named_parameters():
            if name != "base_layer" and not name.startswith("base_layer."):
                yield name, param


class AdapterByName(TypedDict):
    """An adapter spec by registry name, as :meth:`Adapter.config` writes it: ``{name, init_args}``."""

    name: str
    init_args: NotRequired[dict[str, Any]]


class Adapter:
    """Base of all adapters; subclasses implement :meth:`build_layers` and take config values in ``__init__``.

    The arguments a subclass was constructed with are recorded, so :meth:`config` can say how to
    build it again (``ADAPTERS.build(adapter.config())``).
    """

    mergeable: bool = False  # can merge() fold the update into the frozen weights (and remove() unwrap them)?

    def __new__(cls, *args: Any, **kwargs: Any) -> Adapter:
        self = super().__new__(cls)
        signature = inspect.signature(cls.__init__)
        # bind_partial: copy/pickle call __new__ without arguments; __init__ reports real mistakes
        bound = signature.bind_partial(self, *args, **kwargs)
        bound.apply_defaults()
        init_args: dict[str, Any] = {}
        for name, value in list(bound.arguments.items())[1:]:
            kind = signature.parameters[name].kind
            if kind is inspect.Parameter.VAR_KEYWORD:
                init_args.update(value)
            elif kind is not inspect.Parameter.VAR_POSITIONAL:
                init_args[name] = list(value) if isinstance(value, tuple) else value
        self._init_args = init_args
        self._backbone = None
        self._layers = {}
        self._originals = {}
        self._enabled = True
        return self

    # to implement -------------------------------------------------------------------------
    def build_layers(self, backbone: nn.Module) -> dict[str, AdapterLayer]:
        """Module path (relative to ``backbone``) → the layer that replaces what is there."""
        raise NotImplementedError(f"{type(self).__name__} must implement build_layers(backbone)")

    # injection ----------------------------------------------------------------------------
    def inject(self, backbone: nn.Module) -> Adapter:
        """Place this adapter's layers into ``backbone``; freezes the backbone; returns ``self``."""
        if self._backbone is not None:
            raise RuntimeError(f"{type(self).__name__} is already injected; build a new adapter for another backbone")
        layers = self.build_layers(backbone)
        if not layers:
            raise ValueError(f"{type(self).__name__} found nothing to adapt in {type(backbone).__name__}")
        backbone.requires_grad_(False)
        for path, layer in layers.items():
            parent, child = _parent(backbone, path)
            self._originals[path] = getattr(parent, child, None)
            setattr(parent, child, layer)
            layer.enabled = self._enabled
            for _, param in layer.adapter_named_parameters():
                param.requires_grad_(True)
        self._backbone = backbone
        self._layers = dict(layers)
        return self

    def remove(self) -> nn.Module:
        """Put the original modules back (merged LoRA weights stay merged); returns the backbone."""
        backbone = self._require()
        for path, original in self._originals.items():
            parent, child = _parent(backbone, path)
            setattr(parent, child, original)
        self._backbone, self._layers, self._originals = None, {}, {}
        return backbone

    @property
    def backbone(self) -> nn.Module:
        return self._require()

    @property
    def layers(self) -> dict[str, AdapterLayer]:
        """Injected layers by module path."""
        self._require()
        return dict(self._layers)

    def _require(self) -> nn.Module:
        if self._backbone is None:
            raise RuntimeError(f"{type(self).__name__} is not injected yet; call inject(backbone) first")
        return self._backbone

    # switching ----------------------------------------------------------------------------
    @property
    def is_enabled(self) -> bool:
        return self._enabled

    def disable(self) -> None:
        self._set_enabled(False)

    def _set_enabled(self, flag: bool) -> None:
        self._enabled = flag
        for layer in self._layers.values():
            layer.enabled = flag

    @contextmanager
    def disabled(self) -> Iterator[Adapter]:
        """Run the frozen backbone: ``with adapter.disabled(): ref = backbone(x)``."""
        previous = self._enabled
        self.disable()
        try:
            yield self
        finally:
            self._set_enabled(previous)

    # parameters ---------------------------------------------------------------------------
    def named_parameters(self) -> Iterator[tuple[str, nn.Parameter]]:
        """Adapter parameters with names relative to the backbone (as in ``backbone.named_parameters()``)."""
        self._require()
        for path, layer in self._layers.items():
            for name, param in layer.adapter_named_parameters():
                yield f"{path}.{name}", param

    def parameters(self) -> Iterator[nn.Parameter]:
        for _, param in self.named_parameters():
            yield param

    def num_parameters(self) -> int:
        """Number of trainable adapter values."""
        return sum(param.numel() for param in self.parameters())

    def state_dict(self) -> dict[str, Tensor]:
        """Adapter parameters only (detached), keyed relative to the backbone."""
        return {name: param.detach() for name, param in self.named_parameters()}

    def load_state_dict(self, state_dict: Mapping[str, Tensor], strict: bool = True) -> None:
        """Copy adapter parameters in; with ``strict`` every key must match, and shapes always."""
        own = dict(self.named_parameters())
        missing = sorted(set(own) - set(state_dict))
        unexpected = sorted(set(state_dict) - set(own))
        if strict and (missing or unexpected):
            raise KeyError(
                f"{type(self).__name__} state dict does not match: missing {missing[:5] or 'none'}, "
                f"unexpected {unexpected[:5] or 'none'}"
            )
        with torch.no_grad():
            for name, value in state_dict.items():
                if name not in own:
                    continue
                if own[name].shape != value.shape:
                    raise ValueError(
                        f"adapter parameter {name}: shape {list(value.shape)} in the state dict, "
                        f"{list(own[name].shape)} in the adapter"
                    )
                own[name].copy_(value)

    # merging ------------------------------------------------------------------------------
    def merge(self) -> None:
        """Fold the update into the frozen weights (outputs unchanged); only where :attr:`mergeable`."""
        raise NotImplementedError(f"{type(self).__name__} is not mergeable: its layers stay in the model")

    # config -------------------------------------------------------------------------------
    def config(self) -> dict[str, Any]:
        """``{"name": ..., "init_args": {...}}``, or ``class_path`` for an unregistered class."""
        cls = type(self)
        for name in ADAPTERS.names():
            if ADAPTERS.get(name) is cls:
                return {"name": name, "init_args": dict(self._init_args)}
        return {"class_path": f"{cls.__module__}.{cls.__qualname__}", "init_args": dict(self._init_args)}

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self._init_args.items())
        state = "not injected" if self._backbone is None else f"{len(self._layers)} layers"
        return f"{type(self).__name__}({args}) [{state}]"


def _parent(root: nn.Module, path: str) -> tuple[nn.Module, str]:
    parent_path, _, child = path.rpartition(".")
    try:
        parent = root.get_submodule(parent_path) if parent_path else root
    except AttributeError as exc:
        raise KeyError(f"backbone has no module {parent_path!r} (needed for {path!r})") from exc
    return parent, child


def find_modules(backbone: nn.Module, targets: list[str] | tuple[str, ...], kind: type[nn.Module]) -> list[str]:
    """Paths of modules of type ``kind`` whose path equals a target or ends with ``"." + target``.

    Every target must match at least once; otherwise the error lists the candidates of that type.
    """
    candidates = [name for name, module in backbone.named_modules() if isinstance(module, kind) and name]
    found: list[str] = []
    for target in targets:
        hits = [name for name in candidates if name == target or name.endswith("." + target)]
        if not hits:
            examples = sorted({name.split(".", 2)[-1] if name.startswith("blocks.") else name for name in candidates})
            raise ValueError(
                f"target {target!r} matches no {kind.__name__} in {type(backbone).__name__}; "
                f"{kind.__name__} modules: {', '.join(examples) or 'none'}"
            )
        found.extend(hit for hit in hits if hit not in found)
    return sorted(found, key=_natural)


def _natural(path: str) -> list:
    return [int(part) if part.isdigit() else part for part in path.split(".")]
