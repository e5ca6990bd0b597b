"""What a signal's trip through a bus does to a value: clip to a range, round to a scale and offset.

:class:`UniformQuantizer` is the simulator's ``measurement_quantizer`` /
``command_quantizer`` for a DBC signal (:func:`hil.can.codec.dbc_quantizer`
builds one from the DBC); being data rather than an opaque function, the
compiled kernel (:mod:`hil.sim.kernel`) applies it with the same float
operations.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["UniformQuantizer"]


@dataclass(frozen=True)
class UniformQuantizer:
    """``round((clip(v, lo, hi) - offset) / scale) * scale + offset``, rounding half to even.

    That is cantools' encode (``raw = round((v - offset) / scale)``, Python's
    ``round``: nearest, ties to even, as :func:`numpy.round`) followed by its
    decode (``raw * scale + offset``); ``clip`` first clips to the signal's
    range ``[lo, hi]`` as the rig's encoders do.
    """

    scale: float
    offset: float = 0.0
    lo: float = -math.inf
    hi: float = math.inf
    clip: bool = True
    label: str = ""

    def __call__(self, v):
        v = np.asarray(v, dtype=float)
        if self.clip:
            v = np.minimum(np.maximum(v, self.lo), self.hi)
        return np.round((v - self.offset) / self.scale) * self.scale + self.offset
