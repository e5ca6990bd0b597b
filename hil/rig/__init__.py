"""The rig's node library: plant, ECU and delay gateway as pure, time-injected objects.

The tables these nodes are configured with are validated by :mod:`hil.scenario`; the
per-frame delay and loss models are :mod:`hil.delay_models`.

The process shells (``hil plant``, ``hil ecu``, ``hil gateway``, ``hil run``)
and the lockstep runner drive these objects; none of them sleeps, opens a
socket or reads a clock.

Modules
-------
node
    What plant and ECU share: receive checks, state machine, latched fail-safe, heartbeat.
plant
    :class:`PlantNode`: the Eq. (5) model along the path, tracking-state publisher, fail-safe.
ecu
    :class:`EcuNode`: :func:`hil.control.factory.make_controller`'s controller on the ECU's clock.
gateway
    :class:`Gateway`: per-direction delay/loss, per-ID order, applied-delay records.
lockstep
    :func:`run_lockstep` and the protocol's gateway half (:class:`LockstepGateway`).
quantization
    :func:`quantization_bound_m`: how far the bus's DBC quantization can move a run.

The process side that drives them (buses, clocks, signals, the orchestrator) is
:mod:`hil.run`, one floor up.

See docs/rig.md and docs/running.md.
"""

from hil.rig.ecu import EcuNode, EcuStats
from hil.rig.gateway import Gateway, GatewayStats
from hil.rig.lockstep import LockstepGateway, LockstepResult, dbc_quantizer, run_lockstep
from hil.rig.quantization import quantization_bound_m
from hil.rig.node import NodeStats
from hil.rig.plant import PlantNode, PlantStats

__all__ = [
    "NodeStats",
    "PlantNode",
    "PlantStats",
    "EcuNode",
    "EcuStats",
    "Gateway",
    "GatewayStats",
    "LockstepGateway",
    "LockstepResult",
    "run_lockstep",
    "dbc_quantizer",
    "quantization_bound_m",
]
