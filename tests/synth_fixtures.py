"""Reusable synthetic-data helpers for tests (not a conftest: wrap them in your own fixtures).

Example::

    @pytest.fixture(scope="session")
    def tiny(tmp_path_factory):
        return tiny_dataset(tmp_path_factory)
"""

from __future__ import annotations

from pathlib import Path


def tiny_dataset(tmp_path_factory, seed: int = 0, workers: int = 2) -> Path:
    """The ``tiny`` synthetic benchmark, generated once per test session and shared by every caller.

    Returns the root; ``root / "traversal"`` and ``root / "hazard"`` hold the two corpora.
    """
    from gaft.data.synth import generate

    root = Path(tmp_path_factory.getbasetemp()) / f"synth_tiny_seed{seed}"
    generate(root, preset="tiny", seed=seed, workers=workers, progress=False)  # returns at once when complete
    return root
