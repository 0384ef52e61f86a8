"""Config values of a step: nested mappings of a command's keys, dotted keys as paths, layers merged.

The study file's overrides, its protocol and its ``slurm`` section are written as a command line writes its
keys (``trainer.max_epochs: 2`` is ``trainer: {max_epochs: 2}``); a step's values are such layers merged,
later winning (:mod:`~gaft.pipelines.study.plan`), then given to the child's jsonargparse parser as one more
``--config``.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import Any


def nest(values: Mapping[str, Any]) -> dict[str, Any]:
    """Dotted keys as paths (``{"a.b": 1}`` → ``{"a": {"b": 1}}``), merged with nested ones, recursively."""
    out: dict[str, Any] = {}
    for key, value in values.items():
        value = nest(value) if isinstance(value, Mapping) else value
        *parents, leaf = str(key).split(".")
        node = out
        for part in parents:
            if not isinstance(node.get(part), dict):
                node[part] = {}
            node = node[part]
        node[leaf] = merge(node[leaf], value) if isinstance(node.get(leaf), dict) and isinstance(value, dict) \
            else value
    return out


def merge(*layers: Mapping[str, Any]) -> dict[str, Any]:
    """Deep merge of nested mappings, later layers winning; a non-mapping value replaces what was there."""
    out: dict[str, Any] = {}
    for layer in layers:
        for key, value in layer.items():
            if isinstance(value, Mapping) and isinstance(out.get(key), dict):
                out[key] = merge(out[key], value)
            else:
                out[key] = json.loads(json.dumps(value)) if isinstance(value, Mapping | list) else value
    return out
