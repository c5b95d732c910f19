"""Quantisation exactly as the CAN codec does it (cantools' linear conversion, numpy-vectorised).

cantools encodes a float as ``raw = round((value - offset) / scale)`` (Python's round: half to even) and
decodes ``raw * scale + offset``. ``np.round`` is also half-to-even, so ``quantise`` reproduces a codec
round trip bit for bit; the simulator uses it to apply the wire resolution without a bus.
"""

from __future__ import annotations

import numpy as np


def quantise(value, scale: float, offset: float = 0.0):
    """Round ``value`` to the grid ``offset + n * scale`` the way an encode/decode round trip does."""
    if scale <= 0:
        return value
    raw = np.round((np.asarray(value, dtype=float) - offset) / scale)
    out = raw * scale + offset
    return float(out) if np.ndim(out) == 0 else out
