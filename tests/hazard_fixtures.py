"""A small hazard set of PNGs for the hazard DataModule, feature extraction, ``gaft test`` and deploy tests."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np


def make_hazard_set(
    root: Path, positives: dict[str, int] | None = None, normals: int = 18, shape=(48, 64), seed: int = 0
) -> Path:
    """A small hazard set of PNGs: light bars (``log``), dark blobs (``protrusion``) and textured normals."""
    positives = positives or {"log": 6, "protrusion": 6}
    rng = np.random.default_rng(seed)
    h, w = shape
    (root / "img").mkdir(parents=True, exist_ok=True)
    lines = ["path,label,scenario,sequence"]
    count = 0

    def write(img: np.ndarray, label: int, scenario: str, sequence: str) -> None:
        nonlocal count
        name = f"img/{count:03d}.png"
        cv2.imwrite(str(root / name), img)
        lines.append(f"{name},{label},{scenario},{sequence}")
        count += 1

    for scenario, n in positives.items():
        for i in range(n):
            img = rng.integers(60, 120, size=(h, w, 3), dtype=np.uint8)
            y = int(rng.integers(h // 2, h - 8))
            if scenario == "log":
                img[y : y + 5, 4 : w - 4] = (200, 220, 230)
            else:
                cv2.circle(img, (int(rng.integers(10, w - 10)), y), 5, (20, 30, 40), -1)
            write(img, 1, scenario, f"{scenario}-run{i // 2}")
    for i in range(normals):
        write(rng.integers(40, 160, size=(h, w, 3), dtype=np.uint8), 0, "", f"traverse{i // 6}")
    (root / "manifest.csv").write_text("\n".join(lines) + "\n")
    return root
