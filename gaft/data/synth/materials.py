"""What the synthetic forest is made of: albedo per material, and the colours of moss, trail, cut wood and canopy.

Albedo is linear RGB at texture value 0 and 1; the shading interpolates between them with a texture.
"""

from __future__ import annotations

import numpy as np

from gaft.data.synth.scene import BARK, LOG, LOG_LIGHT, STUMP, TWIG

F32 = np.float32

# Albedo (linear RGB) at texture value 0 and 1, per material; row 0 is unused (the ground has its own).
MAT_LO = np.array([
    [0, 0, 0], [0.030, 0.024, 0.018], [0.045, 0.032, 0.022], [0.30, 0.26, 0.20], [0.050, 0.034, 0.022],
    [0.012, 0.009, 0.007], [0.10, 0.10, 0.095], [0.012, 0.035, 0.008], [0.06, 0.04, 0.025],
], F32)
MAT_HI = np.array([
    [0, 0, 0], [0.13, 0.11, 0.09], [0.17, 0.13, 0.09], [0.62, 0.56, 0.46], [0.17, 0.12, 0.08],
    [0.055, 0.040, 0.028], [0.30, 0.29, 0.26], [0.07, 0.15, 0.035], [0.20, 0.14, 0.09],
], F32)
CUT_LO = np.array([0.30, 0.21, 0.12], F32)  # sawn/broken end of a log or stump
CUT_HI = np.array([0.52, 0.40, 0.25], F32)
MOSS_LO = np.array([0.030, 0.060, 0.012], F32)
MOSS_HI = np.array([0.10, 0.17, 0.035], F32)
TRAIL = np.array([0.060, 0.042, 0.028], F32)  # trodden soil on the path
CANOPY = np.array([0.02, 0.035, 0.015], F32)  # foliage seen against the sky
IS_CUT = np.isin(np.arange(len(MAT_LO)), (LOG, LOG_LIGHT, STUMP))  # materials with a light sawn end
IS_BARK = np.isin(np.arange(len(MAT_LO)), (BARK, LOG, LOG_LIGHT, STUMP, TWIG))
