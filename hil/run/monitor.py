"""The orchestrator's own view of the bus: progress and fail-safes from the heartbeats, ``RIG_CONTROL`` sent as a level.

:class:`Monitor` joins both segments. It reads ``PATH_PROGRESS`` (the plant's
step, unwrapped) and the nodes' heartbeats (state, first fail-safe and its
time since START) on the plant segment, drains the ECU segment, and repeats
the ``RIG_CONTROL`` command in force every 100 ms. A bus that fails (the
embedded broker gone) raises :class:`~hil.errors.BusError` once, with one line.
"""

from __future__ import annotations

import time

import can

from hil.can.enums import FailsafeReason, NodeState, RigCommand
from hil.errors import BusError

__all__ = ["Monitor", "CONTROL_REPEAT_S"]

#: ``RIG_CONTROL`` is a level: repeated this often [s].
CONTROL_REPEAT_S = 0.1
_BUS_ERRORS = (can.CanError, OSError, BusError)
_MAX_DRAIN = 20000


class Monitor:
    """Reads the plant segment for progress and fail-safes; drains the ECU segment; sends RIG_CONTROL."""

    def __init__(self, buses: dict, db, *, run_id: int, secret: bytes | None, n_steps: int) -> None:
        from hil.can.codec import E2EEncoder
        from hil.can.secoc import SecOCSigner, control_key

        self.buses = buses
        self.db = db
        self.encoders = {seg: E2EEncoder(db, clip=True) for seg in buses}
        # the nodes' keys (hil.run.node_process): one per segment, from the run's secret
        self.signers = {seg: SecOCSigner(db, control_key(secret, run_id, segment=seg)) for seg in buses}
        self.run_id, self.n_steps = run_id, n_steps
        self.ids = {db.get_message_by_name(n).frame_id: db.get_message_by_name(n)
                    for n in ("PATH_PROGRESS", "PLANT_STATUS", "ECU_STATUS", "GATEWAY_STATUS")}
        self.step = -1
        self._step16 = None
        self.path_done_step: int | None = None
        self.state: dict[str, int] = {}
        self.failsafe: dict[str, tuple[str, float]] = {}  # node -> (reason, t since START)
        self.t_start: float | None = None
        self.command = RigCommand.IDLE
        self._next_control = 0.0

    def control_frame(self, segment: str, command: RigCommand) -> can.Message:
        """The ``RIG_CONTROL`` frame of ``command`` for ``segment``."""
        return self.encoders[segment].encode("RIG_CONTROL", self.signers[segment].sign({"COMMAND": int(command)}))

    def send_control(self, command: RigCommand, *, order=("plant", "ecu")) -> None:
        """Send ``command`` on the segments in ``order`` (plant first: it leads the run) and keep repeating it."""
        self.command = command
        for seg in order:
            frame = self.control_frame(seg, command)
            try:
                self.buses[seg].send(frame)
            except _BUS_ERRORS as exc:
                raise BusError(f"cannot send RIG_CONTROL on the {seg} segment: {exc}") from exc
        self._next_control = time.monotonic() + CONTROL_REPEAT_S

    def poll(self, timeout_s: float) -> None:
        """Take the frames waiting (up to ``timeout_s`` for the first), repeat RIG_CONTROL when due.

        Raises
        ------
        BusError
            A segment failed (e.g. the embedded broker went away).
        """
        from hil.can.codec import decode_payload

        plant, ecu = self.buses["plant"], self.buses["ecu"]
        try:
            msg = plant.recv(timeout_s)
            for _ in range(_MAX_DRAIN):
                if msg is None:
                    break
                m = self.ids.get(msg.arbitration_id)
                if m is not None and len(msg.data) == m.length:
                    try:
                        self._handle(m.name, decode_payload(m, bytes(msg.data)))
                    except Exception:  # noqa: BLE001 - a bad frame is counted by the nodes, not here
                        pass
                msg = plant.recv(0)
            for _ in range(_MAX_DRAIN):
                if ecu.recv(0) is None:
                    break
        except _BUS_ERRORS as exc:
            raise BusError(f"lost the bus: {exc}") from exc
        if self.command != RigCommand.IDLE and time.monotonic() >= self._next_control:
            self.send_control(self.command)

    def _handle(self, name: str, v: dict) -> None:
        now = time.monotonic()
        if name == "PATH_PROGRESS":
            s16 = int(v["STEP"])
            if self._step16 is None:
                self.step = s16
            else:
                self.step += (s16 - self._step16) % 65536
            self._step16 = s16
            if int(v["PATH_DONE"]) and self.path_done_step is None:
                self.path_done_step = self.step
            return
        node = {"PLANT_STATUS": "plant", "ECU_STATUS": "ecu", "GATEWAY_STATUS": "gateway"}[name]
        state = int(v["NODE_STATE"])
        self.state[node] = state
        if state == NodeState.FAILSAFE and node not in self.failsafe:
            t = now - self.t_start if self.t_start is not None else 0.0
            self.failsafe[node] = (FailsafeReason(int(v["FAILSAFE_REASON"])).name, t)

    def failsafe_text(self) -> str:
        """``plant entered fail-safe INPUT_TIMEOUT at t=2.1 s; ...`` (empty when none)."""
        return "; ".join(f"{n} entered fail-safe {r} at t={t:.1f} s" for n, (r, t) in self.failsafe.items())

    def close(self) -> None:
        for bus in self.buses.values():
            try:
                bus.shutdown()
            except Exception:  # noqa: BLE001 - closing is best effort
                pass
