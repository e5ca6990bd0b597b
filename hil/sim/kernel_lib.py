"""Finding, building and loading the compiled closed-loop kernel (``hil/sim/_kernel.c``).

The kernel is a plain C loop called through :mod:`ctypes`. Where it comes from,
in order:

1. the extension ``hil.sim._kernel`` that ``pip install`` (``./rig/setup``)
   built next to this file (``setup.py``, ``optional=True``);
2. otherwise a copy built once with the system C compiler (``cc``, or ``$CC``)
   into ``$XDG_CACHE_HOME/hil`` (``~/.cache/hil``), named by the source's
   SHA-256, e.g. after ``git pull`` brought a new ``_kernel.c`` into an
   editable install;
3. otherwise none: :func:`load_kernel` returns ``None`` with the reason, and the
   simulator steps the controller objects instead (one line on stderr says so).

A binary is used only if it was built from exactly the ``_kernel.c`` beside
this file (the source hash is compiled in) and speaks the expected ABI, so a
stale build can never stand in for the source.
"""

from __future__ import annotations

import ctypes
import hashlib
import importlib.machinery
import logging
import os
import shutil
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

__all__ = ["KernelLib", "load_kernel", "kernel_unavailable_reason", "SOURCE", "COMPILE_FLAGS", "DESIGN_FN"]

log = logging.getLogger("hil.sim")

SOURCE = Path(__file__).with_name("_kernel.c")
#: The ABI this Python side speaks (``HIL_KERNEL_ABI`` in the C source).
ABI = 4
#: Flags of every build (setup.py passes the same): no FMA contraction, no reassociation.
COMPILE_FLAGS = ("-O3", "-ffp-contract=off", "-fno-fast-math")
#: ``hil_design_fn``: ``int64 design(run_id, delay_steps, double *weights, double *p_bar, int64 capacity)``.
DESIGN_FN = ctypes.CFUNCTYPE(ctypes.c_int64, ctypes.c_int64, ctypes.c_int64, ctypes.POINTER(ctypes.c_double),
                             ctypes.POINTER(ctypes.c_double), ctypes.c_int64)


@dataclass
class KernelLib:
    """A loaded kernel: the ctypes library, where it came from and how long loading (or building) took."""

    lib: ctypes.CDLL
    origin: str  # "extension" or "cache"
    path: Path
    load_s: float
    built: bool = False  # compiled on this call (first run)


_STATE: dict = {}


def _source_hash() -> str:
    return hashlib.sha256(SOURCE.read_bytes()).hexdigest()


def _open(path: Path, digest: str) -> ctypes.CDLL | None:
    try:
        lib = ctypes.CDLL(str(path))
        lib.hil_kernel_abi.restype = ctypes.c_int64
        lib.hil_kernel_source_hash.restype = ctypes.c_char_p
        lib.hil_kernel_sizeof_run.restype = ctypes.c_int64
        lib.hil_kernel_run.restype = ctypes.c_int64
        lib.hil_kernel_run.argtypes = [ctypes.c_void_p, ctypes.c_int64, ctypes.c_int64, ctypes.c_void_p,
                                       ctypes.c_void_p, DESIGN_FN]
    except (OSError, AttributeError):
        return None
    if lib.hil_kernel_abi() != ABI or lib.hil_kernel_source_hash().decode() != digest:
        return None
    return lib


def _extension_candidates() -> list[Path]:
    here = SOURCE.parent
    return [here / f"_kernel{suffix}" for suffix in importlib.machinery.EXTENSION_SUFFIXES]


def cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "hil"


def _build(target: Path, digest: str) -> str | None:
    """Compile the source into ``target`` (atomically); returns an error text or None."""
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if not cc:
        return "no C compiler (cc/gcc) on PATH"
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=target.name, suffix=".tmp", dir=target.parent)
    os.close(fd)
    cmd = [cc, *COMPILE_FLAGS, "-shared", "-fPIC", f'-DHIL_KERNEL_SOURCE_HASH="{digest}"', str(SOURCE), "-o", tmp,
           "-lm"]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    except (OSError, subprocess.TimeoutExpired) as exc:
        os.unlink(tmp)
        return f"{cc} failed: {exc}"
    if proc.returncode != 0:
        os.unlink(tmp)
        first = (proc.stderr.strip().splitlines() or ["no output"])[0]
        return f"{cc} failed: {first}"
    os.replace(tmp, target)  # atomic: concurrent builders never see half a file
    return None


def load_kernel(*, build: bool = True) -> KernelLib | None:
    """The kernel library, loading (and if needed building) it once per process; ``None`` if unavailable."""
    if "result" in _STATE:
        return _STATE["result"]
    t0 = time.perf_counter()
    result, reason = None, None
    if os.environ.get("HIL_NO_KERNEL"):
        reason = "disabled by HIL_NO_KERNEL"
    else:
        try:
            digest = _source_hash()
        except OSError as exc:
            digest, reason = None, f"kernel source unreadable: {exc}"
        if digest:
            for cand in _extension_candidates():
                lib = _open(cand, digest) if cand.exists() else None
                if lib is not None:
                    result = KernelLib(lib, "extension", cand, time.perf_counter() - t0)
                    break
            if result is None:
                cached = cache_dir() / f"kernel-{digest[:16]}.so"
                lib = _open(cached, digest) if cached.exists() else None
                built = False
                if lib is None and build:
                    try:
                        reason = _build(cached, digest)
                    except OSError as exc:
                        reason = f"cannot build in {cached.parent}: {exc}"
                    lib = None if reason else _open(cached, digest)
                    built = lib is not None
                    if lib is None and reason is None:
                        reason = f"built {cached} but it does not load"
                if lib is not None:
                    result = KernelLib(lib, "cache", cached, time.perf_counter() - t0, built=built)
                elif reason is None:
                    reason = "no built kernel (pip install -e . builds it)"
    _STATE["result"], _STATE["reason"] = result, reason
    return result


def kernel_unavailable_reason() -> str | None:
    """Why :func:`load_kernel` returned ``None`` (``None`` if it loaded or was not tried)."""
    return _STATE.get("reason")
