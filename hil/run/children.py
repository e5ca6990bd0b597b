"""The rig's child processes: started in their own session, watched through their status lines, stopped in steps.

:class:`Child` is one process (``python -m hil.cli.main ...``): stderr to a
log file, stdout read without blocking for its ``ready``/``done`` lines.
:func:`wait_ready` blocks until a set of children printed ``ready`` (naming
the one that did not). :meth:`Child.stop` waits for a voluntary exit, then
escalates SIGINT -> SIGTERM -> SIGKILL; with ``while_busy_s`` it keeps waiting
after SIGINT for as long as the process is still working (its CPU time or a
file it writes keeps growing), so a logger writing out its backlog is not
killed while it makes progress, and :attr:`Child.killed` says when it had to be.
"""

from __future__ import annotations

import logging
import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

from hil.errors import RigProcessError

__all__ = ["Child", "wait_ready", "child_env", "hil_argv", "PARENT_PID_ENV"]

log = logging.getLogger("hil.run")

#: Environment variable with the orchestrator's pid (children die with it; :func:`hil.run.process.die_with_parent`).
PARENT_PID_ENV = "HIL_PARENT_PID"
_ROOT = str(Path(__file__).resolve().parents[2])


def child_env() -> dict:
    """The children's environment: this tree first on ``PYTHONPATH``, the parent's pid, unbuffered output."""
    env = dict(os.environ)
    env["PYTHONPATH"] = _ROOT + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env[PARENT_PID_ENV] = str(os.getpid())
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


def hil_argv(*args) -> list[str]:
    """``python -m hil.cli.main ARGS`` with this interpreter."""
    return [sys.executable, "-m", "hil.cli.main", *[str(a) for a in args]]


def _cpu_ticks(pid: int) -> int | None:
    """User + system CPU time of a process in clock ticks (``/proc/<pid>/stat``), None where unreadable."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as fh:
            fields = fh.read().rsplit(b")", 1)[1].split()
        return int(fields[11]) + int(fields[12])
    except (OSError, IndexError, ValueError):
        return None


class Child:
    """One rig process: started in its own session, stderr to a log file, stdout read for status lines."""

    def __init__(self, name: str, argv: list[str], *, log_path: Path, env: dict) -> None:
        self.name = name
        self.argv = argv
        self.log_path = log_path
        log_path.parent.mkdir(parents=True, exist_ok=True)
        self._log = open(log_path, "wb")
        try:
            self.proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=self._log,
                                         env=env, start_new_session=True)
        except OSError as exc:
            self._log.close()
            raise RigProcessError(f"cannot start {name}: {exc}") from exc
        os.set_blocking(self.proc.stdout.fileno(), False)
        self._buf = b""
        self.lines: list[str] = []
        self.ready_line: str | None = None
        self.stop_requested = False
        self.killed = False
        self.exit_t_s: float | None = None

    @property
    def pid(self) -> int:
        return self.proc.pid

    def poll_lines(self) -> None:
        """Read what the child printed (never blocks)."""
        try:
            data = os.read(self.proc.stdout.fileno(), 65536)
        except (BlockingIOError, InterruptedError):
            return
        except (OSError, ValueError):
            data = b""
        if not data:
            return
        self._buf += data
        *lines, self._buf = self._buf.split(b"\n")
        for raw in lines:
            line = raw.decode("utf-8", "replace").strip()
            self.lines.append(line)
            if self.ready_line is None and line.split(" ", 1)[0] == "ready":
                self.ready_line = line

    @property
    def done(self) -> bool:
        """Whether the child printed its ``done`` line (a node that ran all its steps)."""
        return any(line.split(" ", 1)[0] == "done" for line in self.lines)

    def ready_info(self) -> dict:
        """``key=value`` words of the ready line."""
        words = (self.ready_line or "").split()[1:]
        return dict(w.split("=", 1) for w in words if "=" in w)

    @property
    def returncode(self) -> int | None:
        return self.proc.poll()

    def stderr_tail(self, n: int = 1) -> str:
        """The last ``n`` non-empty lines of its stderr log."""
        try:
            text = self.log_path.read_text(encoding="utf-8", errors="replace")
        except OSError:
            return ""
        lines = [ln for ln in text.splitlines() if ln.strip()]
        return " | ".join(lines[-n:])

    def _wait_while_busy(self, idle_s: float, max_s: float, watch: Path | None) -> None:
        """Wait for the exit while the process keeps working: at most ``idle_s`` without progress, ``max_s`` in all."""
        t_end = time.monotonic() + max_s
        last = (_cpu_ticks(self.pid), _size(watch))
        t_progress = time.monotonic()
        while time.monotonic() < t_end:
            try:
                self.proc.wait(min(0.5, idle_s))
                return
            except subprocess.TimeoutExpired:
                pass
            now = (_cpu_ticks(self.pid), _size(watch))
            if now != last:
                last, t_progress = now, time.monotonic()
            elif time.monotonic() - t_progress >= idle_s:
                return

    def stop(self, *, wait_first_s: float = 0.0, int_s: float = 5.0, term_s: float = 3.0,
             while_busy_s: float | None = None, watch: Path | None = None) -> int:
        """Wait ``wait_first_s`` for a voluntary exit, then SIGINT, SIGTERM, SIGKILL; returns the status.

        With ``while_busy_s``, after SIGINT the wait goes on for as long as the
        process makes progress (CPU time, or the size of ``watch``), up to
        ``int_s`` in all, and gives up after ``while_busy_s`` without progress.
        :attr:`killed` is set when SIGKILL was needed.
        """
        self.stop_requested = True
        for sig, timeout in ((None, wait_first_s), (signal.SIGINT, int_s), (signal.SIGTERM, term_s),
                             (signal.SIGKILL, 5.0)):
            if self.proc.poll() is not None:
                break
            if sig is not None:
                try:
                    os.kill(self.proc.pid, sig)
                except ProcessLookupError:
                    break
                self.killed = sig == signal.SIGKILL
            if sig == signal.SIGINT and while_busy_s is not None:
                self._wait_while_busy(while_busy_s, timeout, watch)
                if self.proc.poll() is None:
                    log.warning("hil run: %s did not finish after SIGINT (%.0f s without progress or %.0f s in all)",
                                self.name, while_busy_s, timeout)
                continue
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                if sig is not None:
                    log.warning("hil run: %s did not stop on %s within %.0f s", self.name, sig.name, timeout)
        self.poll_lines()
        self.close()
        return self.proc.wait()

    def close(self) -> None:
        if not self._log.closed:
            self._log.close()
        if self.proc.stdout and not self.proc.stdout.closed and self.proc.poll() is not None:
            self.proc.stdout.close()


def _size(path: Path | None) -> int | None:
    if path is None:
        return None
    try:
        return path.stat().st_size
    except OSError:
        return None


def wait_ready(children: list[Child], timeout_s: float, *, abort=None) -> bool:
    """Block until every child printed its ``ready`` line; False if ``abort()`` became true first.

    Raises
    ------
    RigProcessError
        A child exited first, or did not come up within ``timeout_s`` (the message names it).
    """
    t_end = time.monotonic() + timeout_s
    while True:
        pending = [c for c in children if c.ready_line is None]
        if not pending:
            return True
        if abort is not None and abort():
            return False
        for c in pending:
            c.poll_lines()
            code = c.returncode
            if c.ready_line is None and code is not None:
                c.poll_lines()
                if c.ready_line is None:
                    why = c.stderr_tail() or "no message"
                    raise RigProcessError(f"{c.name} exited with status {code} before it was ready: {why} "
                                          f"(log: {c.log_path})")
        if time.monotonic() > t_end:
            names = ", ".join(c.name for c in pending)
            raise RigProcessError(f"{names} did not come up within {timeout_s:g} s "
                                  f"(no ready line; logs in {pending[0].log_path.parent})")
        fds = [c.proc.stdout.fileno() for c in pending if c.proc.stdout and not c.proc.stdout.closed]
        select.select(fds, [], [], 0.05)
