"""Shared builders for the pretraining tests: the tiny pretraining corpus and a tiny pretrained stand-in."""

from __future__ import annotations

from pathlib import Path


def pretrain_corpus(tmp_path_factory, seed: int = 1) -> Path:
    """The ``pretrain_tiny`` corpus (24 RGB-D frames, 3 sequences), generated once per session; its traversal root."""
    from gaft.data.synth import generate

    root = Path(tmp_path_factory.getbasetemp()) / f"synth_pretrain_tiny_seed{seed}"
    generate(root, preset="pretrain_tiny", seed=seed, workers=1, progress=False)  # returns at once when complete
    return root / "traversal"
