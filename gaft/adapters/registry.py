"""``ADAPTERS``: the adapter registry.

The built-ins register on import of :mod:`gaft.adapters`; plugins through the ``gaft.adapters`` entry points.
"""

from __future__ import annotations

from gaft.registry import Registry

ADAPTERS = Registry("adapter", "gaft.adapters")
