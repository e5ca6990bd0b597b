"""One DBC signal compiled for decoding whole columns: :class:`SignalSpec`, and the type cantools gives it.

With the first eight payload bytes as a little-endian ``uint64`` ``w``, an
Intel signal of ``n`` bits starting at bit ``s`` is ``(w >> s) & (2**n -
1)``; a Motorola signal is the same on the byte-swapped word with ``s``
replaced by the position of its least significant bit, ``8 (7 - s // 8) + s
% 8 - n + 1`` (DBC numbering: ``s`` is the most significant bit); a signed
value is then sign-extended from bit ``n - 1``, an IEEE float reinterpreted
from its bits, and ``raw * scale + offset`` done as cantools does it (see
:mod:`hil.logs.decode`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["SignalSpec", "signal_kind", "signal_spec"]

_U64 = np.uint64


@dataclass(frozen=True)
class SignalSpec:
    """One signal, compiled for vectorized decoding.

    Attributes
    ----------
    name, unit : str
    shift : int
        Position of the signal's least significant bit in the payload word
        (little-endian word for Intel signals, byte-swapped for Motorola).
    length : int
        Bits.
    big_endian, is_signed, is_float : bool
    scale, offset : int or float
        cantools' conversion; ``integer`` when the result is an int.
    """

    name: str
    unit: str
    shift: int
    length: int
    big_endian: bool
    is_signed: bool
    is_float: bool
    scale: float
    offset: float
    integer: bool

    def raw(self, word: np.ndarray) -> np.ndarray:
        """Raw (unscaled) values from payload words (``uint64``, already byte-swapped if Motorola)."""
        mask = _U64((1 << self.length) - 1) if self.length < 64 else _U64(0xFFFFFFFFFFFFFFFF)
        bits = (word >> _U64(self.shift)) & mask
        if self.is_float:
            if self.length == 32:
                with np.errstate(invalid="ignore"):  # signalling NaN patterns are values too
                    return bits.astype(np.uint32).view(np.float32).astype(np.float64)
            return bits.view(np.float64)
        if self.is_signed:  # two's complement: move the sign bit to bit 63, shift back arithmetically
            up = np.int64(64 - self.length)
            return (bits << up.astype(np.uint64)).view(np.int64) >> up
        return bits if self.length == 64 else bits.astype(np.int64)

    def scaled(self, raw: np.ndarray) -> np.ndarray:
        """cantools' ``raw_to_scaled`` on arrays (identical float operations)."""
        if self.scale == 1 and self.offset == 0:
            return raw
        if self.integer:
            return raw * int(self.scale) + int(self.offset)
        return raw.astype(np.float64) * self.scale + self.offset


def signal_kind(sig) -> str:
    """``"int"``, ``"uint"`` (unsigned 64-bit raw, no scaling) or ``"float"``: the type cantools decodes ``sig`` to."""
    if sig.is_float or not isinstance(sig.conversion.raw_to_scaled(0, decode_choices=False), int):
        return "float"
    if sig.length >= 64 and not sig.is_signed and sig.conversion.scale >= 0:
        return "uint"
    return "int"


def signal_spec(sig) -> SignalSpec | None:
    conv = sig.conversion
    scale, offset = conv.scale, conv.offset
    integer = (not sig.is_float) and isinstance(conv.raw_to_scaled(0, decode_choices=False), int)
    n = sig.length
    if sig.is_float and n not in (32, 64):
        return None
    if sig.byte_order == "little_endian":
        shift, big = sig.start, False
    else:
        msb = 8 * (7 - sig.start // 8) + sig.start % 8
        shift, big = msb - n + 1, True
    if shift < 0 or shift + n > 64:
        return None
    if integer and n >= 53 and (scale != 1 or offset != 0):
        return None  # int64 overflow risk; cantools per frame
    return SignalSpec(sig.name, sig.unit or "", shift, n, big, bool(sig.is_signed), bool(sig.is_float),
                      scale, offset, integer)


