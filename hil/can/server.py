"""Start and stop an embedded-bus broker from Python: :class:`EmbeddedBusServer`."""

from __future__ import annotations

import json
import logging
import os
import select
import subprocess
import sys
import threading
from pathlib import Path

from hil.can import auth
from hil.can.broker import DEFAULT_HELLO_TIMEOUT_S, DEFAULT_MAX_QUEUE_BYTES, DEFAULT_MAX_REJECTS, serve
from hil.can.wire import parse_address
from hil.errors import BusError

__all__ = ["EmbeddedBusServer"]

logger = logging.getLogger(__name__)


class EmbeddedBusServer:
    """An embedded-bus broker (:mod:`hil.can.broker`) in its own process or in a thread.

    Parameters
    ----------
    address
        Listen address, ``"127.0.0.1:0"`` (default: a free port) or
        ``"127.0.0.1:PORT"`` or ``"unix:PATH"``. Only loopback hosts.
    in_process
        ``False`` (default) runs the broker in its own OS process, which ends
        by itself if this process dies; ``True`` runs it in a thread here.
    key, key_file
        The run's secret, or a key file holding it (:mod:`hil.can.auth`);
        neither: the secret from ``HIL_BUS_KEY_FILE`` / ``HIL_BUS_KEY_FD`` if
        set, else the broker is open (any local process can join) and
        :attr:`authenticated` is False. ``key=b""`` forces an open broker.
    max_queue_bytes, max_rejects, hello_timeout_s
        See :func:`hil.can.broker.serve`.
    ready_timeout_s
        How long :meth:`start` waits for the broker to accept connections.

    Examples
    --------
    >>> with EmbeddedBusServer() as server:                      # doctest: +SKIP
    ...     a = EmbeddedBus("vcan0", address=server.address)
    ...     b = EmbeddedBus("vcan0", address=server.address)
    ...     a.send(can.Message(arbitration_id=0x100, data=b"hi", is_extended_id=False))
    ...     b.recv(1.0).data
    bytearray(b'hi')
    """

    def __init__(self, address: str = "127.0.0.1:0", *, in_process: bool = False, key: bytes | None = None,
                 key_file: str | os.PathLike | None = None, max_queue_bytes: int = DEFAULT_MAX_QUEUE_BYTES,
                 max_rejects: int = DEFAULT_MAX_REJECTS, hello_timeout_s: float = DEFAULT_HELLO_TIMEOUT_S,
                 ready_timeout_s: float = 20.0) -> None:
        parse_address(address)  # validate early
        self.requested_address = address
        self.in_process = in_process
        if key is None:
            key = auth.load_secret(key_file)
        self._key = key or None
        self.max_queue_bytes = max_queue_bytes
        self.max_rejects = max_rejects
        self.hello_timeout_s = hello_timeout_s
        self.ready_timeout_s = ready_timeout_s
        self.address: str | None = None
        #: The broker's counters when it stopped (:meth:`hil.can.broker.BrokerStats.to_dict`), after :meth:`stop`.
        self.final_stats: dict | None = None
        self._proc: subprocess.Popen | None = None
        self._thread: threading.Thread | None = None
        self._broker = None
        self._stop_w: int | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None

    @property
    def authenticated(self) -> bool:
        """Whether clients must prove they hold the run's secret."""
        return self._key is not None

    @property
    def ready(self) -> bool:
        """Whether the broker is accepting connections."""
        return self._ready.is_set() and self.running

    @property
    def pid(self) -> int | None:
        """OS process id of the broker (``None`` when it runs in a thread or is stopped)."""
        return self._proc.pid if self._proc is not None else None

    @property
    def running(self) -> bool:
        """Whether the broker thread or process is alive."""
        if self._proc is not None:
            return self._proc.poll() is None
        return self._thread is not None and self._thread.is_alive()

    def exited_within(self, timeout_s: float) -> bool:
        """Whether the broker has stopped, waiting up to ``timeout_s`` [s] for it to.

        A client sees the broker's sockets close while its process is still exiting (the kernel
        closes a dying process's descriptors before its parent can reap it), so "the bus was lost"
        is followed by "the broker exited" a moment later, longer on a loaded host.
        """
        if self._proc is not None:
            try:
                self._proc.wait(timeout=max(0.0, timeout_s))
            except subprocess.TimeoutExpired:
                return False
            return True
        if self._thread is not None:
            self._thread.join(max(0.0, timeout_s))
            return not self._thread.is_alive()
        return True

    def wait_ready(self, timeout_s: float | None = None) -> bool:
        """Block until the broker accepts connections; ``False`` on timeout."""
        return self._ready.wait(self.ready_timeout_s if timeout_s is None else timeout_s)

    def start(self) -> "EmbeddedBusServer":
        """Start the broker and wait until it is ready.

        Raises
        ------
        BusError
            If it is already running, or did not become ready in time.
        """
        if self.running:
            raise BusError("embedded bus broker already running")
        self._ready.clear()
        self.final_stats = None
        if self.in_process:
            self._start_thread()
        else:
            self._start_process()
        logger.info("embedded bus broker at %s: %s", self.address,
                    "clients must prove the run's key" if self._key else
                    f"open, any local process can join (set {auth.KEY_FILE_ENV} for authenticated clients)")
        return self

    def _serve_kwargs(self) -> dict:
        return dict(key=self._key, max_queue_bytes=self.max_queue_bytes, max_rejects=self.max_rejects,
                    hello_timeout_s=self.hello_timeout_s)

    def _start_thread(self) -> None:
        r, w = os.pipe()
        self._stop_w = w

        def on_start(broker) -> None:
            self._broker = broker

        def on_stats(stats: dict) -> None:
            self.final_stats = stats

        def target() -> None:
            try:
                serve(self.requested_address, r, on_ready=self._set_ready, on_stats=on_stats, on_start=on_start,
                      **self._serve_kwargs())
            except BaseException as exc:  # reported by start()
                self._error = exc
                self._ready.set()
            finally:
                os.close(r)

        self._thread = threading.Thread(target=target, name="hil-embedded-bus", daemon=True)
        self._thread.start()
        if not self._ready.wait(self.ready_timeout_s) or self._error is not None:
            self.stop()
            raise BusError(f"embedded bus broker did not start: {self._error}")

    def _start_process(self) -> None:
        env = dict(os.environ)
        root = str(Path(__file__).resolve().parents[2])
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        argv = [sys.executable, "-m", "hil.can.broker_cli", "--address", self.requested_address,
                "--max-queue-bytes", str(self.max_queue_bytes), "--max-rejects", str(self.max_rejects),
                "--hello-timeout", repr(self.hello_timeout_s)]
        pass_fds: tuple = ()
        key_r = None
        if self._key:
            key_r, key_w = os.pipe()  # the secret through an inherited pipe: never on a command line or disk
            os.write(key_w, self._key)
            os.close(key_w)
            argv += ["--key-fd", str(key_r)]
            pass_fds = (key_r,)
        else:
            argv += ["--open"]
        try:
            self._proc = subprocess.Popen(
                argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env, pass_fds=pass_fds,
                # Its own session: a Ctrl-C in the terminal must not cut the bus while the nodes are
                # still shutting down (the logger flushing its last frames); stdin EOF stops it.
                start_new_session=True,
            )
        finally:
            if key_r is not None:
                os.close(key_r)
        ready, _, _ = select.select([self._proc.stdout], [], [], self.ready_timeout_s)
        line = self._proc.stdout.readline().decode().strip() if ready else ""
        if not line.startswith("READY "):
            code = self._proc.poll()
            self.stop()
            why = f"exited with code {code}" if code is not None else f"not ready within {self.ready_timeout_s} s"
            raise BusError(f"embedded bus broker on {self.requested_address} {why}")
        self._set_ready(line.split()[1])

    def _set_ready(self, address: str) -> None:
        self.address = address
        self._ready.set()

    def stats(self, timeout_s: float = 5.0) -> dict | None:
        """The broker's counters now (:meth:`hil.can.broker.BrokerStats.to_dict`); ``None`` if it is not running."""
        if self._broker is not None and self.running:
            return self._broker.stats.to_dict()
        proc = self._proc
        if proc is None or proc.poll() is not None:
            return self.final_stats
        try:
            proc.stdin.write(b"stats\n")
            proc.stdin.flush()
        except OSError:
            return None
        return self._read_stats(proc, timeout_s)

    @staticmethod
    def _read_stats(proc: subprocess.Popen, timeout_s: float) -> dict | None:
        fd = proc.stdout
        while True:
            ready, _, _ = select.select([fd], [], [], timeout_s)
            if not ready:
                return None
            line = fd.readline()
            if not line:
                return None
            if line.startswith(b"STATS "):
                try:
                    return json.loads(line[6:])
                except ValueError:
                    return None

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the broker (clients see their connection close); keeps :attr:`final_stats`. Idempotent."""
        if self._proc is not None:
            proc, self._proc = self._proc, None
            try:
                proc.stdin.close()  # EOF on its stdin stops it
                proc.wait(timeout_s)
                stats = self._read_stats(proc, 0.5)
                if stats is not None:
                    self.final_stats = stats
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            except (OSError, ValueError):
                pass
            finally:
                proc.stdout.close()
        if self._thread is not None:
            if self._stop_w is not None:
                os.close(self._stop_w)
                self._stop_w = None
            self._thread.join(timeout_s)
            self._thread = None
            self._broker = None
        if self._ready.is_set() and self.final_stats is not None:
            st = self.final_stats
            abnormal = (st.get("rejected_total") or st.get("auth_failures") or st.get("hello_failures")
                        or st.get("clients_cut_off") or st.get("slow_clients_dropped"))
            # one line, JSON: what a run's summary can take over (and the forgery benchmark reads)
            logger.log(logging.INFO if abnormal else logging.DEBUG, "embedded bus broker stopped: %s",
                       json.dumps({k: v for k, v in st.items() if k != "clients"}, separators=(",", ":")))
        self._ready.clear()

    def __enter__(self) -> "EmbeddedBusServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
