"""Numbers and lines as bytes, a whole column at a time: the text writers' (CSV, JSON lines) vectorized core.

A line is a sequence of *pieces*: constant bytes, or a column of numbers or
names. Every piece becomes a matrix of bytes (one row per line, as wide as
its widest value) and a mask of the bytes that belong to the text; the lines
are the masked bytes in row order (one boolean gather), and lines of several
groups (one group per DBC message) are interleaved into log order by one
more gather. No Python code runs per line or per value on the fast path.

Numbers are written as Python's ``repr`` writes them, so a value reads back
to the same double and the text is the one Python shows:

* integers: their decimal digits;
* floats with a decimal grid (``v = N / 10**k``, ``N < 2**51``, ``1e-4 <=
  |v| < 1e16``, e.g. a DBC value ``raw * 1e-06`` or a candump timestamp): the
  digits of ``N`` with the point before the last ``k``, trailing zeros cut
  (one kept); then no shorter decimal maps to the same double (the grid is
  coarser than its spacing), which is ``repr``'s rule;
* any other float (and NaN, infinities) through ``repr`` itself, one by one
  (``nan``/``inf`` spelled as given by ``nonfinite``).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["Piece", "const", "ints", "floats", "names", "lines", "interleave", "decimals_of"]

_DIGITS = 20
_POW10 = 10 ** np.arange(19, dtype=np.int64)
_LIMIT = float(1 << 51)


class Piece:
    """A column of text: ``data`` (rows x width bytes, or 1 x width for a constant) and ``keep`` (same shape)."""

    __slots__ = ("data", "keep")

    def __init__(self, data: np.ndarray, keep: np.ndarray) -> None:
        self.data, self.keep = data, keep

    def when(self, present: np.ndarray | None) -> "Piece":
        """The piece only on rows where ``present`` (else nothing)."""
        if present is None:
            return self
        keep = np.broadcast_to(self.keep, (present.size, self.keep.shape[1])) & present[:, None]
        data = np.broadcast_to(self.data, keep.shape)
        return Piece(data, keep)


def const(text: str | bytes) -> Piece:
    """The same bytes on every line."""
    b = np.frombuffer(text.encode() if isinstance(text, str) else text, dtype=np.uint8)[None, :]
    return Piece(b, np.ones_like(b, dtype=bool))


_QUADS = np.frombuffer("".join(f"{i:04d}" for i in range(10000)).encode(), dtype=np.uint8).reshape(10000, 4)


def _width(mag: np.ndarray, at_least: int = 1) -> int:
    """Digits of the largest value (at least ``at_least``), rounded up to whole groups of four."""
    top = int(mag.max()) if mag.size else 0
    d = max(len(str(top)), at_least)
    return min(-(-d // 4) * 4, _DIGITS)


def _digit_matrix(mag: np.ndarray, width: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Decimal digits (ASCII) of non-negative integers, right-aligned in ``width`` columns (a multiple of 4,
    default: as the largest needs), and the mask of the significant ones (the last digit always)."""
    n = mag.size
    w = _width(mag) if width is None else width
    out = np.empty((n, w), dtype=np.uint8)
    if n and int(mag.max()) < (1 << 62):
        v = mag.astype(np.int64)
        ndig = np.searchsorted(_POW10[1:], v, side="right") + 1
        for j in range(w - 4, -1, -4):
            out[:, j: j + 4] = _QUADS[v % 10000]
            if j:
                v = v // 10000
        return out, np.arange(w) >= (w - ndig)[:, None]
    v = mag.astype(np.uint64)
    for j in range(w - 4, -1, -4):
        out[:, j: j + 4] = _QUADS[(v % np.uint64(10000)).astype(np.int64)]
        v //= np.uint64(10000)
    nz = out != 48
    first = np.where(nz.any(axis=1), nz.argmax(axis=1), w - 1)
    return out, np.arange(w) >= first[:, None]


def ints(values: np.ndarray) -> Piece:
    """Integers (int64 or uint64) as decimal text."""
    v = np.asarray(values)
    if v.dtype.kind == "u":
        digits, keep = _digit_matrix(v.astype(np.uint64))
        return Piece(digits, keep)
    neg = v < 0
    mag = np.where(neg, -(v + 1), v).astype(np.uint64) + neg.astype(np.uint64)  # |v| without overflow at int64 min
    digits, lead = _digit_matrix(mag)
    n, w = digits.shape
    data = np.empty((n, w + 1), dtype=np.uint8)
    keep = np.empty((n, w + 1), dtype=bool)
    data[:, 0], keep[:, 0] = 45, neg
    data[:, 1:], keep[:, 1:] = digits, lead
    return Piece(data, keep)


def decimals_of(x: float) -> int:
    """Decimal places of a float's shortest text (``1e-05`` -> 5, ``0.25`` -> 2, ``3.0`` -> 0), at most 15."""
    if not math.isfinite(x) or x == 0:
        return 0
    text = repr(abs(float(x)))
    if "e" in text:
        mant, _, exp = text.partition("e")
        d = len(mant.partition(".")[2].rstrip("0")) - int(exp)
    else:
        d = len(text.partition(".")[2].rstrip("0"))
    return int(min(max(d, 0), 15))


def floats(values: np.ndarray, k: int, nonfinite=("nan", "inf", "-inf")) -> Piece:
    """Floats as ``repr`` writes them; ``k`` the decimal places of the grid tried first (see the module docstring).

    ``nonfinite`` spells NaN, +inf, -inf (e.g. ``("null",) * 3`` for JSON).
    """
    v = np.asarray(values, dtype=np.float64)
    n = v.size
    k = int(min(max(k, 0), 15))
    p10 = float(10 ** k)
    a = np.abs(v)
    with np.errstate(invalid="ignore", over="ignore"):
        scaled = np.rint(a * p10)
        ok = (scaled < _LIMIT) & (((a >= 1e-4) & (a < 1e16)) | (v == 0))  # NaN and inf fail the first test
        ok &= np.where(ok, scaled, 0.0) / p10 == np.where(ok, a, 0.0)
    N = np.where(ok, scaled, 0.0).astype(np.int64)
    width = _width(N, k + 1)
    digits, lead = _digit_matrix(N, width)
    point = width - k  # the point goes before the last k digits: one digit at least on each side
    kk = max(k, 1)
    data = np.empty((n, point + 2 + kk), dtype=np.uint8)
    keep = np.empty(data.shape, dtype=bool)
    data[:, 0], keep[:, 0] = 45, np.signbit(v)
    data[:, 1: point + 1], keep[:, 1: point + 1] = digits[:, :point], lead[:, :point]
    keep[:, point] = True
    data[:, point + 1], keep[:, point + 1] = 46, True
    if k:
        frac = digits[:, point:]
        nz = frac != 48
        last = np.where(nz.any(axis=1), k - 1 - nz[:, ::-1].argmax(axis=1), 0)
        data[:, point + 2:], keep[:, point + 2:] = frac, np.arange(k) <= last[:, None]
    else:
        data[:, point + 2], keep[:, point + 2] = 48, True
    keep &= ok[:, None]
    slow = np.flatnonzero(~ok)
    if slow.size:  # repr of each distinct value once (recorded signals repeat their values)
        uniq, inv = np.unique(v[slow], return_inverse=True)
        data, keep = _patch(data, keep, slow, [_repr(x, nonfinite) for x in uniq.tolist()], inv)
    return Piece(data, keep)


def _repr(x: float, nonfinite) -> str:
    if math.isfinite(x):
        return repr(x)
    return nonfinite[0] if x != x else (nonfinite[1] if x > 0 else nonfinite[2])


def _patch(data: np.ndarray, keep: np.ndarray, rows: np.ndarray, texts: list[str], which: np.ndarray):
    """Rows ``rows`` replaced by ``texts[which]`` (left-aligned, the matrix widened if needed)."""
    width = max(max(map(len, texts)), data.shape[1])
    if width > data.shape[1]:
        pad = width - data.shape[1]
        data = np.hstack((data, np.zeros((data.shape[0], pad), np.uint8)))
        keep = np.hstack((keep, np.zeros((keep.shape[0], pad), bool)))
    blob = "".join(t.ljust(width, "\0") for t in texts).encode("latin-1")
    table = np.frombuffer(blob, dtype=np.uint8).reshape(len(texts), width)
    data[rows] = table[which]
    keep[rows] = data[rows] != 0
    return data, keep


def names(codes: np.ndarray, table: list[str]) -> Piece:
    """Row ``i`` is ``table[codes[i]]`` (text already escaped/quoted as the format needs)."""
    enc = [t.encode("utf-8") for t in table] or [b""]
    width = max(1, max(map(len, enc)))
    lut = np.frombuffer(b"".join(e.ljust(width, b"\0") for e in enc), dtype=np.uint8).reshape(len(enc), width)
    lens = np.fromiter(map(len, enc), dtype=np.int64, count=len(enc))
    c = np.asarray(codes, dtype=np.int64)
    return Piece(lut[c], np.arange(width) < lens[c][:, None])


def lines(pieces: list[Piece], n: int) -> np.ndarray:
    """``n`` lines of the pieces in order: the bytes of every line, in order."""
    if n == 0:
        return np.zeros(0, np.uint8)
    width = sum(p.data.shape[1] for p in pieces)
    data = np.empty((n, width), dtype=np.uint8)
    keep = np.empty((n, width), dtype=bool)
    c = 0
    for p in pieces:
        w = p.data.shape[1]
        data[:, c: c + w], keep[:, c: c + w] = p.data, p.keep
        c += w
    return data[keep]


def interleave(groups: list[tuple[np.ndarray, np.ndarray]], total: int) -> bytes:
    """Lines of several groups ``(bytes of the group's lines, output row of each line)`` merged into row order.

    Every line ends with a newline (the last piece of a line is one).
    """
    if not groups:
        return b""
    if len(groups) == 1:
        return groups[0][0].tobytes()
    out = np.empty(total, dtype=object)
    for blob, rows in groups:
        out[rows] = blob.tobytes().split(b"\n")[:-1]
    return b"\n".join(out.tolist()) + b"\n"
