"""Preview figure of one frame's prior: RGB | depth | height above the plane | M*, with colour bars."""

from __future__ import annotations

import io
import os

import numpy as np

from gaft.io import atomic_write


def save_preview(path: str | os.PathLike, rgb: np.ndarray | None, depth: np.ndarray, result, title: str = "") -> None:
    """Write the side-by-side PNG atomically.

    ``rgb``: [S, S, 3] uint8 or None; ``depth``: [S, S] metres (0 invalid); ``result``: a PriorResult.
    """
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    fig = Figure(figsize=(16, 4.4), dpi=80)
    axes = fig.subplots(1, 4)
    if rgb is not None:
        axes[0].imshow(rgb)
    axes[0].set_title("RGB (preprocessed)")
    shown = np.where(depth > 0, depth, np.nan)
    im = axes[1].imshow(shown, cmap="viridis")
    fig.colorbar(im, ax=axes[1], fraction=0.046, pad=0.02, label="m")
    axes[1].set_title("depth (white: invalid)")
    if result.height is not None:
        limit = 1.0
        im = axes[2].imshow(np.clip(result.height, -limit, limit), cmap="coolwarm", vmin=-limit, vmax=limit)
        fig.colorbar(im, ax=axes[2], fraction=0.046, pad=0.02, label="m")
        axes[2].set_title("height above plane")
    else:
        axes[2].text(0.5, 0.5, result.failure or "no plane", ha="center", va="center", transform=axes[2].transAxes)
        axes[2].set_title("height above plane")
    im = axes[3].imshow(result.prior, cmap="magma", vmin=0.0, vmax=1.0)
    fig.colorbar(im, ax=axes[3], fraction=0.046, pad=0.02)
    axes[3].set_title("M*" + (f" (invalid: {result.failure})" if result.failure else ""))
    for ax in axes:
        ax.set_xticks([])
        ax.set_yticks([])
    if title:
        fig.suptitle(title)
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", bbox_inches="tight")
    atomic_write(path, buffer.getvalue())
