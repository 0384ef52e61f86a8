"""The pretraining corpus (``gaft synth --preset pretrain``): RGB-D only, its own scenes, the benchmark unchanged."""

from __future__ import annotations

import csv
import hashlib
import json

from pretrain_fixtures import pretrain_corpus
from synth_fixtures import tiny_dataset

from gaft.data.rgbd import TraversalSet
from gaft.data.synth import settings_for


def _digests(root):
    with open(root / "manifest.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    return {hashlib.sha256((root / r["rgb"]).read_bytes()).hexdigest() for r in rows}, rows


def test_pretrain_corpus_is_rgbd_only_with_its_own_frames(tmp_path_factory):
    corpus = pretrain_corpus(tmp_path_factory)  # seed 1, shared with the other pretraining tests
    meta = json.loads((corpus.parent / "synth.json").read_text())
    assert meta["corpus"] == "pretrain" and set(meta["counts"]) == {"traversal"}
    assert not (corpus.parent / "hazard").exists() and set(meta["cameras"]) == {"traversal"}
    traversal = TraversalSet(corpus)  # the Stage 1 format: the readers and gaft pretrain take it as it is
    assert len(traversal) == 24 and all(f.startswith("pre") for f in traversal.frame_ids)
    assert traversal.frame(0).depth.max() > 0
    ours, rows = _digests(corpus)
    benchmark, _ = _digests(tiny_dataset(tmp_path_factory) / "traversal")
    assert len(ours) == len(rows) and not ours & benchmark  # no frame of Stage 1's set


def test_benchmark_settings_carry_no_corpus_key():
    # so that folders generated before the pretraining presets existed still match their settings
    assert "corpus" not in settings_for("small") and "corpus" not in settings_for("tiny", seed=3)
    assert settings_for("pretrain")["corpus"] == "pretrain"
