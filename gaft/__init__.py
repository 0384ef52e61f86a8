"""gaft: Geo-Anchored Fine-Tuning of DINOv2 for hazard identification from rare failures.

The package's public face: ``from gaft import HazardDetector`` loads an exported detector bundle without
the training stack (:mod:`gaft.deploy`); everything else lives in the layers listed in the README.
"""

from gaft.version import __version__

__all__ = ["HazardDetector", "__version__"]


def __getattr__(name: str):
    # imported on first use, so that `import gaft` (and every `gaft.x` import) stays light
    if name == "HazardDetector":
        from gaft.deploy import HazardDetector

        return HazardDetector
    raise AttributeError(f"module 'gaft' has no attribute {name!r}")
