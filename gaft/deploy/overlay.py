"""Overlays of ``gaft detect``: the rollout heatmap blended on the frame, with the probability and the alarm.

The detector sees the bottom-centre square crop of the frame (docs/method.md §3), so its heatmap is drawn on
that crop box; the box's outline is red while the temporal alarm is on, green otherwise. Overlays are PNGs,
one per frame (``OUT/overlays/<frame>.png``), or one MP4 (``OUT/overlay.mp4``, the first frame's size,
the source's frame rate or :data:`DEFAULT_FPS`).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from gaft.camera import crop_box

OVERLAY_MODES = ("none", "png", "mp4")
DEFAULT_FPS = 10.0
ALPHA = 0.45  # weight of the heatmap in the blend
_RED, _GREEN, _WHITE, _BLACK = (0, 0, 255), (0, 200, 0), (255, 255, 255), (0, 0, 0)  # BGR


def draw_overlay(rgb: np.ndarray, heatmap: np.ndarray, probability: float, alarm: bool, above: bool,
                 threshold: float, size: int = 224, crop: int = 448) -> np.ndarray:
    """The overlay of one frame as BGR uint8 [H, W, 3] (ready for ``cv2.imwrite`` / ``VideoWriter``).

    Args:
        rgb: uint8 [H, W, 3] frame.
        heatmap: [h, w] float in [0, 1], on the detector's crop.
        probability, threshold: the frame's hazard probability and the probability at the detector's threshold.
        alarm: the temporal alarm; above: the frame alone reaches the threshold.
        size, crop: the detector's input size and crop (where the heatmap lies in the frame).
    """
    frame = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR)
    h, w = frame.shape[:2]
    box = crop_box(h, w, size=size, crop=crop)
    heat = np.clip(np.nan_to_num(np.asarray(heatmap, dtype=np.float32)), 0.0, 1.0)
    heat = cv2.resize(heat, (box.side, box.side), interpolation=cv2.INTER_LINEAR)
    colour = cv2.applyColorMap((heat * 255.0 + 0.5).astype(np.uint8), cv2.COLORMAP_JET)
    window = frame[box.y0 : box.y0 + box.side, box.x0 : box.x0 + box.side]
    frame[box.y0 : box.y0 + box.side, box.x0 : box.x0 + box.side] = cv2.addWeighted(
        window, 1.0 - ALPHA, colour, ALPHA, 0.0
    )
    edge = _RED if alarm else _GREEN
    thick = max(2, round(min(h, w) / 160))
    cv2.rectangle(frame, (box.x0, box.y0), (box.x0 + box.side - 1, box.y0 + box.side - 1), edge, thick)
    text = f"p={probability:.3f} (thr {threshold:.3f})" + ("  ALARM" if alarm else "  frame above" if above else "")
    scale = max(0.4, min(h, w) / 600)
    (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    cv2.rectangle(frame, (0, 0), (min(w, tw + 12), th + base + 10), _BLACK, -1)
    cv2.putText(frame, text, (6, th + 5), cv2.FONT_HERSHEY_SIMPLEX, scale, _RED if alarm else _WHITE, 1,
                cv2.LINE_AA)
    return frame


class OverlayWriter:
    """Writes overlays as PNGs or one MP4; ``mode`` ``none`` writes nothing."""

    def __init__(self, mode: str, out_dir: str | Path, fps: float | None = None) -> None:
        if mode not in OVERLAY_MODES:
            raise ValueError(f"overlay must be one of {', '.join(OVERLAY_MODES)}, got {mode!r}")
        self.mode = mode
        self.out = Path(out_dir)
        self.fps = float(fps) if fps else DEFAULT_FPS
        self._video: cv2.VideoWriter | None = None
        self._size: tuple[int, int] | None = None
        self.written = 0
        if mode == "png":
            (self.out / "overlays").mkdir(parents=True, exist_ok=True)

    @property
    def path(self) -> Path | None:
        return {"png": self.out / "overlays", "mp4": self.out / "overlay.mp4"}.get(self.mode)

    def write(self, index: int, bgr: np.ndarray) -> None:
        if self.mode == "png":
            cv2.imwrite(str(self.out / "overlays" / f"{index:06d}.png"), bgr)
        elif self.mode == "mp4":
            if self._video is None:
                self._size = (bgr.shape[1], bgr.shape[0])
                self._video = cv2.VideoWriter(str(self.out / "overlay.mp4"), cv2.VideoWriter_fourcc(*"mp4v"),
                                              self.fps, self._size)
                if not self._video.isOpened():
                    raise OSError(f"{self.out / 'overlay.mp4'}: OpenCV cannot write an MP4 (mp4v) here")
            if (bgr.shape[1], bgr.shape[0]) != self._size:
                bgr = cv2.resize(bgr, self._size, interpolation=cv2.INTER_AREA)
            self._video.write(bgr)
        else:
            return
        self.written += 1

    def close(self) -> None:
        if self._video is not None:
            self._video.release()
            self._video = None
