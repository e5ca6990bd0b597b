"""Vector BLF: python-can's ``BLFReader`` fed a validated object stream, so that no object can stall it.

python-can's reader trusts every object's size: an object of size 0 with an
unknown header version makes its inner loop stand still for ever (100 % CPU),
a too-small CAN object is unpacked from its neighbour's bytes, and a
container whose data runs out mid-object ends the container silently.
:class:`BlfStream` is the file-like object handed to it (its public
interface): it reads the file's containers itself, decompresses them (at most
:data:`MAX_CONTAINER` bytes each), checks every object inside and passes on,
as uncompressed containers, only objects that

* start with ``LOBJ`` (after at most 8 bytes of padding, as python-can looks),
* have header version 1 or 2 and a size of at least their headers plus, for
  CAN objects, the record python-can unpacks (sizes below),
* are at most :data:`MAX_OBJECT` bytes long.

A bad object is counted (``"bad BLF object"``) and the stream resynchronizes
at the next ``LOBJ``; a top-level record that is not an object, or a
container that does not decompress, ends the file (a problem, "read up to
there"). Objects split across containers are joined, as python-can does.

Object layouts (Vector's binlog, as python-can unpacks them): base header 16
bytes (``LOBJ``, header size, version, object size, type); version-1 header
16 more bytes, version 2 24; then CAN_MESSAGE(2) 16 bytes, CAN_FD_MESSAGE 84,
CAN_FD_MESSAGE_64 40, CAN_ERROR_EXT 32.
"""

from __future__ import annotations

import os
import struct
import zlib
from collections.abc import Iterator

import can

from hil.errors import LogError
from hil.logs.damage import one_line
from hil.logs.formats.base import LogReader, ProgressGuard, quiet_logger

__all__ = ["BlfLogReader", "BlfStream", "MAX_OBJECT", "MAX_CONTAINER"]

#: Largest inner object passed on [bytes] (CAN objects are < 200).
MAX_OBJECT = 1 << 20
#: Largest decompressed container [bytes] (writers use 128 KiB).
MAX_CONTAINER = 1 << 24
#: Largest file header [bytes] (python-can's is 144).
MAX_HEADER = 1 << 16

_BASE = struct.Struct("<4sHHLL")
_CONTAINER = struct.Struct("<H6xL4x")
_LOG_CONTAINER = 10
_HEADER_SIZE = {1: 16, 2: 24}
_CAN_RECORD = {1: 16, 86: 16, 100: 84, 101: 40, 73: 32}


class BlfStream:
    """A BLF file as python-can may read it: the header, then one clean uncompressed container per container.

    Parameters
    ----------
    fh : binary file
    stats : ReadStats
        Where bad objects and problems are counted.
    path : path
        For the messages.
    """

    def __init__(self, fh, stats, path) -> None:
        self._fh = fh
        self._stats = stats
        self._path = path
        self._buf = bytearray()
        self._tail = b""
        self._pieces = self._generate()
        self.can_objects = 0  # CAN objects passed on (the progress guard's count)
        self.declared_size = 0  # the file size the header declares (0: not known)

    def read(self, n: int = -1) -> bytes:
        while (n < 0 or len(self._buf) < n) and self._pieces is not None:
            try:
                self._buf += next(self._pieces)
            except StopIteration:
                self._pieces = None
        if n < 0:
            n = len(self._buf)
        out = bytes(self._buf[:n])
        del self._buf[:n]
        return out

    def close(self) -> None:  # python-can's stop(); the reader that opened the file closes it
        pass

    def _generate(self) -> Iterator[bytes]:
        head = self._fh.read(8)
        if len(head) < 8 or head[:4] != b"LOGG":
            yield head
            return
        size = int.from_bytes(head[4:8], "little")
        if not 144 <= size <= MAX_HEADER:
            raise LogError(f"{self._path}: not a BLF file (header size {size})")
        rest = self._fh.read(size - 8)
        if len(rest) >= 16:
            self.declared_size = int.from_bytes(rest[8:16], "little")
        yield head + rest
        offset = size
        while True:
            base = self._fh.read(_BASE.size)
            if not base:
                return
            if len(base) < _BASE.size:
                if not self.declared_size:  # else the reader compares the sizes
                    self._stats.problem(f"{self._path}: cut short at byte {offset}; read up to there")
                return
            sig, _, _, obj_size, obj_type = _BASE.unpack(base)
            if sig != b"LOBJ" or obj_size < _BASE.size or obj_size > MAX_CONTAINER + 64:
                self._stats.problem(f"{self._path}: no valid BLF object at byte {offset}; read up to there")
                return
            body = self._fh.read(obj_size - _BASE.size)
            self._fh.read(obj_size % 4)
            offset += obj_size + obj_size % 4
            if obj_type != _LOG_CONTAINER or len(body) < _CONTAINER.size:
                continue
            data = self._unpack(body, offset)
            if data is None:
                return
            clean = self._clean(self._tail + data)
            if clean:
                yield _container(clean)

    def _unpack(self, body: bytes, offset: int) -> bytes | None:
        method, _ = _CONTAINER.unpack_from(body)
        data = body[_CONTAINER.size:]
        if method == 0:
            return data
        if method == 2:
            try:
                z = zlib.decompressobj()
                out = z.decompress(data, MAX_CONTAINER)
                if z.unconsumed_tail:
                    raise zlib.error(f"more than {MAX_CONTAINER} bytes")
                return out
            except zlib.error as exc:
                self._stats.problem(f"{self._path}: container before byte {offset} does not decompress "
                                    f"({one_line(exc)}); read up to there")
                return None
        self._stats.damage(f"byte {offset}", f"compression method {method}", "bad BLF container")
        return b""

    def _clean(self, data: bytes) -> bytes:
        """The complete, valid objects of ``data`` (kept for the next container: an object it starts)."""
        out = bytearray()
        pos, end = 0, len(data)
        while True:
            at = data.find(b"LOBJ", pos, pos + 8)
            if at < 0:
                if pos + 8 > end:
                    self._tail = data[pos:]
                    return bytes(out)
                at = data.find(b"LOBJ", pos + 1)
                self._stats.damage(f"container byte {pos}", data[pos: pos + 16].hex(), "bad BLF object")
                if at < 0:
                    self._tail = b""
                    return bytes(out)
            if at + _BASE.size > end:
                self._tail = data[at:]
                return bytes(out)
            _, _, version, obj_size, obj_type = _BASE.unpack_from(data, at)
            need = _BASE.size + _HEADER_SIZE.get(version, 0) + _CAN_RECORD.get(obj_type, 0)
            if version not in _HEADER_SIZE or obj_size < need or obj_size > MAX_OBJECT:
                self._stats.damage(f"container byte {at}", data[at: at + 16].hex(), "bad BLF object")
                pos = at + 4
                continue
            if at + obj_size > end:
                self._tail = data[at:]
                return bytes(out)
            out += data[at: at + obj_size] + bytes(-obj_size % 4)
            if obj_type in _CAN_RECORD:
                self.can_objects += 1
            pos = at + obj_size


def _container(data: bytes) -> bytes:
    size = _BASE.size + _CONTAINER.size + len(data)
    obj = _BASE.pack(b"LOBJ", _BASE.size, 1, size, _LOG_CONTAINER) + _CONTAINER.pack(0, len(data)) + data
    return obj + bytes(size % 4)


class BlfLogReader(LogReader):
    """Vector BLF files (python-can's :class:`can.BLFReader` over a :class:`BlfStream`)."""

    format = "blf"

    def messages_of_file(self) -> Iterator[can.Message]:
        try:
            fh = open(self.path, "rb")
        except OSError as exc:
            raise LogError(f"cannot open {self.path}: {exc.strerror or exc}") from None
        with fh, quiet_logger("can.io.blf"):
            actual = os.fstat(fh.fileno()).st_size
            stream = BlfStream(fh, self.stats, self.path)
            try:
                reader = can.BLFReader(stream)
            except LogError:
                raise
            except Exception as exc:
                raise LogError(f"{self.path}: not a BLF file ({one_line(exc)})") from None
            guard = ProgressGuard(lambda: stream.can_objects, "python-can's BLFReader")
            it = iter(reader)
            while True:
                try:
                    msg = next(it)
                except StopIteration:
                    break
                except (OSError, EOFError) as exc:
                    self.stats.problem(f"{self.path}: read error after {guard.yielded} frames ({one_line(exc)}); "
                                       "read up to there")
                    break
                except LogError:
                    raise
                except Exception as exc:  # python-can on an object the stream let through
                    self.stats.problem(f"{self.path}: damaged after {guard.yielded} frames ({one_line(exc)}); "
                                       "read up to there")
                    break
                if not guard.advanced():
                    self.stats.problem(guard.message(self.path))
                    break
                yield msg
            expected = stream.declared_size
            if expected and actual != expected:
                self.stats.problem(f"{self.path}: the BLF header says {expected} bytes, the file has {actual} "
                                   f"(cut short or damaged); read {guard.yielded} frames")
        if self.stats.problems and guard.yielded == 0 and not self.stats.damaged:
            raise LogError(self.stats.problems[-1].replace("; read 0 frames", "; no frame readable"))
