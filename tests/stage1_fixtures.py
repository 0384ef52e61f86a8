"""A small Stage 1 traversal set from the analytic RGB-D fixtures: boxes on flat ground, several sequences."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from rgbd_fixtures import NATIVE, Box, Scene, render, write_set


def make_traversal(root: Path, frames: int = 8, sequences: int = 4, failed: tuple[int, ...] = (),
                   seed: int = 0) -> Path:
    """``frames`` 224x224 frames (preprocessing is the identity) in ``sequences`` sequences.

    Frames listed in ``failed`` have no valid depth, so their prior fails (``no_valid_depth``).
    """
    rng = np.random.default_rng(seed)
    pairs, names, seqs = [], [], []
    for i in range(frames):
        box = Box(-0.3 + 0.4 * rng.random(), 0.1 + 0.4 * rng.random(), 1.0 + rng.random(), 1.6 + rng.random(),
                  0.1 + 0.3 * rng.random())
        scene = Scene(camera_height=0.35 + 0.1 * rng.random(), pitch_deg=20 + 10 * rng.random(), boxes=[box])
        r = render(scene, NATIVE, 224, 224)
        rgb = r.rgb()
        noise = rng.integers(-20, 20, size=rgb.shape)  # texture, so the images are not flat colour fields
        rgb = np.clip(rgb.astype(int) + noise, 0, 255).astype(np.uint8)
        depth = np.zeros_like(r.depth) if i in failed else r.depth
        pairs.append((rgb, depth))
        names.append(f"f{i:03d}")
        seqs.append(f"seq{i % sequences}")
    return write_set(Path(root), pairs, NATIVE, depth_format="npy", sequences=seqs, names=names)


def counting_export(log: str | Path):
    """A replacement of ``GeoAnchoredAdaptation.export_adapter`` that also appends ``{"rank", "file"}`` of every
    adapter file written to the JSON-lines file ``log`` (set it on the class in a process of its own, or with
    a monkeypatch)."""
    import json
    import os

    from gaft.modules.stage1 import GeoAnchoredAdaptation

    export = GeoAnchoredAdaptation.export_adapter

    def counted(self, path, **facts):
        with open(log, "a") as handle:
            handle.write(json.dumps({"rank": self.global_rank, "file": os.path.basename(path)}) + "\n")
        return export(self, path, **facts)

    return counted
