"""Named values of the DBC's enum signals (its ``VAL_`` tables).

The DBC is the source of truth; these classes give the processes readable
constants, and ``tests/test_can_codec.py`` checks that they equal the DBC's
tables name for name and value for value.
"""

from __future__ import annotations

from enum import IntEnum

__all__ = ["RigCommand", "ControllerMode", "NodeState", "FailsafeReason", "CMD_AGE_NONE", "CMD_SEQ_MODULO"]


class RigCommand(IntEnum):
    """``RIG_CONTROL.COMMAND``: the state the orchestrator asks for."""

    IDLE = 0
    START = 1
    STOP = 2
    RESET = 3


class ControllerMode(IntEnum):
    """``STEERING_CMD.MODE``: which controller produced the command."""

    IDLE = 0
    PID = 1
    MCDOB_PID = 2  #: modified CDOB + PID (Fig. 8 + Section 2.3.3)
    CDOB_PID = 3  #: standard CDOB + PID (Fig. 6)
    SMITH_PID = 4  #: Smith predictor + PID (baseline the paper does not have)
    FSP_PID = 5  #: filtered Smith predictor + PID (docs/robustness.md)
    RCDOB_PID = 6  #: robust modified CDOB + PID (docs/robustness.md)
    FAILSAFE = 14


class NodeState(IntEnum):
    """``*_STATUS.NODE_STATE``: a node's state machine."""

    INIT = 0
    READY = 1
    RUNNING = 2
    FAILSAFE = 3
    STOPPED = 4


class FailsafeReason(IntEnum):
    """``*_STATUS.FAILSAFE_REASON``: the first cause of a node's fail-safe."""

    NONE = 0
    INPUT_TIMEOUT = 1
    BAD_CRC = 2
    STALE_COUNTER = 3
    COUNTER_JUMP = 4
    WRONG_DLC = 5
    DEADLINE_OVERRUN = 6
    RIG_STOP = 7
    PEER_FAILSAFE = 8
    BUS_ERROR = 9
    INTERNAL_ERROR = 10
    TRACKING_LIMIT = 11
    FOREIGN_SENDER = 12  #: frames with the node's own transmit IDs that it did not send (a second sender)


#: ``TRACKING_AUX.CMD_AGE`` meaning "no command applied" (before the first one, in fail-safe) or an
#: age of this many steps or more: the signal's largest value.
CMD_AGE_NONE = 511
#: ``TRACKING_AUX.CMD_SEQ`` counts the plant's accepted commands modulo this.
CMD_SEQ_MODULO = 128
