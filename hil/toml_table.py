"""The one TOML validator: typed keys out of a table, one-line errors that name the file, table and key.

Every configuration file of the project (scenarios, sweeps, budgets, the
``[path]`` table) is read with :func:`load_toml` and taken apart with
:class:`Table`, so the same mistake gets the same message everywhere::

    t = Table(data["plant"], "s.toml: [plant]")
    timeout = t.number("command_timeout_s", 0.02, above=0.0)   # "... must be > 0, got -1"
    rejects = t.integer("max_consecutive_rejects", 3, min=1, max=1000)
    t.done()                                                    # "...: unknown key(s) timeout; allowed: ..."

A :class:`Table` pops each key it is asked for; :meth:`Table.done` reports
whatever is left, so an unknown key is always an error. Messages are one
line, values are shown with ``repr`` and shortened (:func:`shown`), and the
error class is chosen by the caller (:class:`~hil.errors.ConfigError` by
default, :class:`~hil.errors.PathError` for paths).
"""

from __future__ import annotations

import math
import tomllib
from os import PathLike
from pathlib import Path
from typing import Any

from hil.errors import ConfigError

__all__ = ["Table", "load_toml", "shown", "MISSING"]


class _Missing:
    def __repr__(self) -> str:
        return "MISSING"


#: Default meaning "the key is required".
MISSING: Any = _Missing()

#: Longest rendering of a bad value in a message (characters).
MAX_SHOWN = 60


def shown(value: Any) -> str:
    """``repr(value)`` made safe for a one-line message: control characters escaped, long values cut."""
    text = repr(value)
    text = "".join(c if c.isprintable() else f"\\x{ord(c):02x}" for c in text)
    return text if len(text) <= MAX_SHOWN else text[: MAX_SHOWN - 3] + "..."


def load_toml(file: str | PathLike, what: str = "file") -> dict:
    """Read and parse a TOML file; a missing, unreadable or malformed file is one :class:`ConfigError` line.

    Parameters
    ----------
    file
        The file.
    what
        What it is, for the messages (``"scenario"``, ``"budget"``, ...).
    """
    p = Path(file)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{what} file not found: {p}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"cannot read {what} file {p}: {exc}") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: malformed TOML: {exc}") from None


def _kind_name(kind: type | tuple) -> str:
    kinds = kind if isinstance(kind, tuple) else (kind,)
    return "/".join({"str": "string", "dict": "table", "list": "array", "bool": "boolean"}.get(k.__name__, k.__name__)
                    for k in kinds)


class Table:
    """Typed keys taken out of one TOML table; what is left is reported by :meth:`done`.

    Parameters
    ----------
    data
        The parsed table (a ``dict``); anything else is an error.
    where
        How messages name the table, e.g. ``"s.toml: [plant]"``; keys are appended as
        ``"s.toml: [plant].command_timeout_s"``.
    error
        Exception class raised (a :class:`~hil.errors.HilError` subclass).
    """

    def __init__(self, data: Any, where: str, *, error: type[Exception] = ConfigError) -> None:
        self.where = where
        self.error = error
        if not isinstance(data, dict):
            raise error(f"{where} must be a table, got {shown(data)}")
        self.data = dict(data)
        self._allowed: list[str] = []

    # -- plumbing -----------------------------------------------------------------------
    def key_name(self, key: str) -> str:
        """How a key of this table is named in messages."""
        return f"{self.where}.{key}"

    def fail(self, message: str) -> Exception:
        """An error about this table (``raise t.fail("...")``)."""
        return self.error(f"{self.where}: {message}")

    def has(self, key: str) -> bool:
        """Whether the table (still) holds ``key`` (which counts as a key this table knows)."""
        self._allowed.append(key)
        return key in self.data

    def _take(self, key: str, default: Any) -> Any:
        self._allowed.append(key)
        if key in self.data:
            return self.data.pop(key)
        if default is MISSING:
            raise self.error(f"{self.where} needs {key}")
        return default

    def raw(self, key: str, default: Any = None) -> Any:
        """The value of ``key`` as parsed, unchecked (for a nested validator); ``default`` if absent."""
        return self._take(key, default)

    # -- typed values -------------------------------------------------------------------
    def value(self, key: str, kind: type | tuple, default: Any = MISSING) -> Any:
        """A value of type ``kind`` (``bool`` is never taken for a number)."""
        if key not in self.data:
            return self._take(key, default)
        v = self._take(key, default)
        kinds = kind if isinstance(kind, tuple) else (kind,)
        if isinstance(v, bool) and bool not in kinds or not isinstance(v, kinds):
            raise self.error(f"{self.key_name(key)} must be a {_kind_name(kind)}, got {shown(v)}")
        return v

    def number(
        self,
        key: str,
        default: Any = MISSING,
        *,
        min: float | None = None,  # noqa: A002 - the TOML-facing names read best
        max: float | None = None,  # noqa: A002
        above: float | None = None,
        below: float | None = None,
    ) -> float:
        """A finite number (ints accepted), within ``[min, max]`` and ``(above, below)`` where given."""
        if key not in self.data:
            return self._take(key, default)
        v = self._take(key, default)
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise self.error(f"{self.key_name(key)} must be a number, got {shown(v)}")
        v = float(v)
        if not math.isfinite(v):
            raise self.error(f"{self.key_name(key)} must be finite, got {shown(v)}")
        for bound, ok, op in ((min, lambda b: v >= b, ">="), (max, lambda b: v <= b, "<="),
                              (above, lambda b: v > b, ">"), (below, lambda b: v < b, "<")):
            if bound is not None and not ok(bound):
                raise self.error(f"{self.key_name(key)} must be {op} {bound:g}, got {shown(v)}")
        return v

    def integer(self, key: str, default: Any = MISSING, *, min: int | None = None, max: int | None = None) -> int:  # noqa: A002
        """An integer within ``min..max`` where given."""
        if key not in self.data:
            return self._take(key, default)
        v = self._take(key, default)
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.error(f"{self.key_name(key)} must be an integer, got {shown(v)}")
        lo = -math.inf if min is None else min
        hi = math.inf if max is None else max
        if not lo <= v <= hi:
            rng = f"within {min}..{max}" if min is not None and max is not None else (
                f">= {min}" if min is not None else f"<= {max}")
            raise self.error(f"{self.key_name(key)} must be {rng}, got {shown(v)}")
        return v

    def string(self, key: str, default: Any = MISSING, *, choices: tuple[str, ...] | None = None) -> str:
        """A non-empty string, one of ``choices`` where given."""
        if key not in self.data:
            return self._take(key, default)
        v = self._take(key, default)
        if choices is not None:
            if v not in choices:
                raise self.error(f"{self.key_name(key)} must be one of {', '.join(choices)}; got {shown(v)}")
            return v
        if not isinstance(v, str) or not v:
            raise self.error(f"{self.key_name(key)} must be a non-empty string, got {shown(v)}")
        return v

    def boolean(self, key: str, default: Any = MISSING) -> bool:
        """``true`` or ``false``."""
        return self.value(key, bool, default)

    def table(self, key: str, *, required: bool = False, inline: bool = False) -> "Table":
        """The sub-table ``key`` as a :class:`Table` (an empty one when absent and not required).

        A section is named like TOML writes it (``s.toml: [plant.vehicle]``); an ``inline`` table,
        a value such as ``fwd = {kind = "uniform", ...}``, like a key (``s.toml: [gateway].fwd``).
        """
        v = self._take(key, MISSING if required else {})
        return Table(v, self.key_name(key) if inline else self.table_name(key), error=self.error)

    def table_name(self, key: str) -> str:
        """How the section ``key`` of this table is named in messages (``s.toml: [plant.vehicle]``)."""
        if self.where.endswith("]"):
            head, _, inner = self.where.rpartition("[")
            return f"{head}[{inner[:-1]}.{key}]"
        return f"{self.where}: [{key}]"

    # -- the end ------------------------------------------------------------------------
    def done(self) -> None:
        """Raise for every key nobody asked for (one line, with the keys this table knows)."""
        if self.data:
            allowed = sorted(set(self._allowed))
            hint = f"; allowed: {', '.join(allowed)}" if allowed else ""
            raise self.error(f"{self.where}: unknown key(s) {', '.join(sorted(map(str, self.data)))}{hint}")
