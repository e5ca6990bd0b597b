"""Stop signals never deadlock a rig process (hil.rt.stop).

A handler that calls ``threading.Event.set()`` deadlocks when a second stop
signal arrives inside the first handler (or inside the loop's
``Event.wait()``): the nested ``set()`` waits for the event's lock, which its
own thread holds. A killed multithreaded orchestrator sends its children one
PDEATHSIG per exiting thread: that is how CI saw a gateway hang after
``kill -9`` of ``hil run``. With the old handler the burst test below hung in
5 runs of 5.
"""

from __future__ import annotations

import ast
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from hil.rt.stop import STOP_SIGNALS, WAIT_SLICE_S, StopFlag

ROOT = Path(__file__).resolve().parents[1]

# The loop of a node (is_set) and of the logger (wait on the flag between ticks), with the handlers every
# rig process installs; it ends by itself once stopped and the burst is over.
CHILD = """
import sys, time
from hil.run.hygiene import install_stop_handlers
stop = install_stop_handlers()
print("ready", flush=True)
sys.stdin.readline()  # the burst is over
while not stop.is_set():
    stop.wait(0.005)
print("stopped", stop.signum, flush=True)
"""


def test_a_burst_of_stop_signals_ends_the_process_instead_of_deadlocking_it():
    t0 = time.monotonic()
    p = subprocess.Popen([sys.executable, "-c", CHILD], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                         cwd=ROOT)
    try:
        assert p.stdout.readline().strip() == "ready"
        start_s = time.monotonic() - t0
        sent = 0
        t_end = time.monotonic() + 2.0
        while time.monotonic() < t_end:  # every stop signal, as fast as this process can send them
            for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT):
                os.kill(p.pid, sig)
                sent += 1
        p.stdin.write("\n")
        p.stdin.flush()
        # a deadlocked process never ends; a live one ends within a wait slice: any bound far above the
        # process's own start-up time tells the two apart on a loaded host
        out, _ = p.communicate(timeout=max(30.0, 20 * start_s))
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert sent > 1000
    assert p.returncode == 0 and out.split()[0] == "stopped"
    assert int(out.split()[1]) in STOP_SIGNALS  # the first signal is kept


def test_the_flag_is_set_once_and_remembers_the_first_signal():
    flag = StopFlag()
    assert not flag.is_set() and flag.signum is None
    flag.on_signal(signal.SIGTERM, None)
    flag.on_signal(signal.SIGINT, None)  # a nested or later signal changes nothing
    assert flag.is_set() and flag.signum == signal.SIGTERM
    flag.set()
    assert flag.is_set() and flag.wait(0.0)


def test_wait_returns_at_its_timeout_when_nothing_stops_it():
    flag = StopFlag()
    t0 = time.monotonic()
    assert flag.wait(3 * WAIT_SLICE_S) is False
    assert time.monotonic() - t0 >= 3 * WAIT_SLICE_S  # never early (time.sleep never returns early)
    assert flag.wait(-1.0) is False


def _signal_handlers_installed(tree: ast.AST):
    for node in ast.walk(tree):
        if (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "signal"
                and isinstance(node.func.value, ast.Name) and node.func.value.id == "signal" and len(node.args) == 2):
            yield node.args[1]


def test_every_signal_handler_in_hil_is_a_stop_flag_or_a_restored_one():
    # The claim behind the burst test, for every process of the rig: a handler only sets a StopFlag
    # (``flag.on_signal``) or is a handler saved earlier being put back (a name).
    seen = 0
    for path in (ROOT / "hil").rglob("*.py"):
        for handler in _signal_handlers_installed(ast.parse(path.read_text(encoding="utf-8"))):
            seen += 1
            ok = isinstance(handler, ast.Name) or (isinstance(handler, ast.Attribute) and handler.attr == "on_signal")
            assert ok, f"{path.relative_to(ROOT)}:{handler.lineno}: a signal handler other than StopFlag.on_signal"
    assert seen >= 5  # nodes, logger, live, replay, orchestrator (and their restores)
