"""How ``hil run`` is asked to run a scenario: :class:`RunOptions`, checked once, and the run folder it may touch.

The run folder is ``<out_dir>/<name>``; ``name`` (default: the scenario's) is a
plain name, never a path, and :func:`prepare_run_dir` refuses to clean
anything that does not lie directly inside ``out_dir``.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

from hil.errors import ConfigError

__all__ = ["RunOptions", "PIN_TARGETS", "check_run_name", "prepare_run_dir", "RUN_FILES"]

#: What ``--cpu NODE=N`` may pin.
PIN_TARGETS = ("plant", "ecu", "gateway", "broker")
#: What an earlier run of the same name left in the folder (removed before a new run).
RUN_FILES = ("run.mcap", "summary.json", "outcome.json", "host_probe.json", "report.*", "*.png")
RUN_SUBDIRS = ("nodes", "logs")


@dataclass(frozen=True)
class RunOptions:
    """How ``hil run`` runs a scenario.

    Attributes
    ----------
    scenario_file
        The scenario TOML.
    out_dir
        Parent of the run folder (``runs``).
    name
        Run folder name (default: the scenario's name); a plain name, not a path.
    clock
        ``"realtime"`` or ``"lockstep"``; ``None``: the scenario's ``[rig].clock``.
    bus
        ``"auto"``, ``"embedded"`` or ``"socketcan"``.
    rt
        Real-time scheduling for the nodes, the broker and the probe.
    duration_s
        Run length (s); ``None``: ``[rig].duration_s``, else path / speed + settle.
    plots
        Write the PNG plots and the report (done on the logs floor after the run).
    probe_s
        Length of the host timing probe (s); 0 skips it.
    cpus
        ``{process: CPU}`` to pin (``plant``, ``ecu``, ``gateway``, ``broker``; none by default).
    ready_timeout_s
        How long a process may take to print its ``ready`` line (s).
    failsafe_grace_s
        How long the run goes on after a fail-safe latched, so the log shows the fail-safe behaviour (s).
    crash_grace_s
        Least time the run goes on after a process died, so the peers' reaction is logged (s).
    logger_idle_s
        At the end, how long the logger may go without progress (CPU time, file size) before it is killed (s).
    logger_max_s
        At the end, the longest the logger is given to finish its file (s).
    progress
        Show a progress display on stderr.
    live
        Serve the run while it runs to Foxglove at this loopback WebSocket address (``hil live``,
        :mod:`hil.run.live`); ``None``: no live server.
    """

    scenario_file: Path
    out_dir: Path = Path("runs")
    name: str | None = None
    clock: str | None = None
    bus: str = "auto"
    rt: bool = True
    duration_s: float | None = None
    plots: bool = True
    probe_s: float = 1.0
    cpus: dict = field(default_factory=dict)
    ready_timeout_s: float = 60.0
    failsafe_grace_s: float = 1.0
    crash_grace_s: float = 0.5
    logger_idle_s: float = 10.0
    logger_max_s: float = 300.0
    progress: bool = True
    live: str | None = None

    def __post_init__(self) -> None:
        if self.name is not None:
            check_run_name(self.name, "--name")
        if self.bus not in ("auto", "embedded", "socketcan"):
            raise ConfigError(f"--bus must be auto, embedded or socketcan, got {self.bus!r}")
        if not self.probe_s >= 0:
            raise ConfigError(f"--probe-s must be >= 0, got {self.probe_s}")
        if not self.ready_timeout_s > 0:
            raise ConfigError(f"--ready-timeout must be > 0 s, got {self.ready_timeout_s}")
        if self.live is not None:
            from hil.run.live import parse_listen

            parse_listen(self.live)
        for node, cpu in self.cpus.items():
            if node not in PIN_TARGETS or not 0 <= int(cpu) < (os.cpu_count() or 1):
                raise ConfigError(f"cannot pin {node} to CPU {cpu}")


def check_run_name(name: str, what: str = "run name") -> str:
    """``name`` if it is a plain folder name; else a one-line :class:`ConfigError`.

    Plain: not empty, not ``.`` or ``..``, no path separator, no NUL, at most 255 bytes.
    """
    seps = {os.sep, "/"} | ({os.altsep} if os.altsep else set())
    if (not isinstance(name, str) or name in ("", ".", "..") or any(s in name for s in seps) or "\0" in name
            or len(name.encode("utf-8", "surrogateescape")) > 255):
        raise ConfigError(f"{what} must be a plain folder name (no '/', not '.' or '..'), got {name!r}")
    return name


def prepare_run_dir(out_dir: Path, name: str) -> Path:
    """Create ``out_dir/name`` and remove what an earlier run of that name left there; returns the folder.

    Raises
    ------
    ConfigError
        ``name`` is not a plain name, or the folder (symlinks resolved) is not directly inside ``out_dir``.
    """
    check_run_name(name)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / name
    if path.is_symlink() or path.resolve().parent != out_dir.resolve():
        raise ConfigError(f"refusing to use {path}: it does not lie inside {out_dir}")
    path.mkdir(exist_ok=True)
    for sub in RUN_SUBDIRS:
        d = path / sub
        if d.is_symlink():
            d.unlink()
        else:
            shutil.rmtree(d, ignore_errors=True)
    for pattern in RUN_FILES:
        for f in path.glob(pattern):
            if f.is_file() or f.is_symlink():
                f.unlink()
    return path
