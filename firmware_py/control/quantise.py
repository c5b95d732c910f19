"""Quantisation exactly as the CAN codec does it (cantools' linear conversion), on floats or numpy arrays.

cantools encodes a float as ``raw = round((value - offset) / scale)`` (Python's round: half to even) and
decodes ``raw * scale + offset``. ``np.round`` is also half-to-even, so ``quantise`` reproduces a codec
round trip bit for bit; the simulator uses it to apply the wire resolution without a bus.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np


def quantise(value: Any, scale: float, offset: float = 0.0) -> Any:
    """Round ``value`` to the grid ``offset + n * scale`` the way an encode/decode round trip does.

    A float gives a float; an array (or any other array-like) gives an array.
    """
    if scale <= 0:
        return value
    if isinstance(value, (float, int)):  # a tuple: isinstance is cheapest with one (np.float64 is a float)
        if not math.isfinite(value):  # inf and NaN stay as they are, as np.round leaves them (a diverged run)
            return value
        return round((value - offset) / scale) * scale + offset
    return np.round((np.asarray(value, dtype=float) - offset) / scale) * scale + offset
