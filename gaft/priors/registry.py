"""``PRIORS``: the prior-variant registry.

The built-ins register on import of :mod:`gaft.priors`; plugins through the ``gaft.priors`` entry points.
"""

from __future__ import annotations

from gaft.registry import Registry

PRIORS = Registry("prior", "gaft.priors")
