"""The rig's CAN layer: DBC, E2E protection, codec, receive validation and buses.

Modules
-------
e2e
    CRC8 SAE J1850 and AUTOSAR E2E Profile 1 (CRC, alive counter).
codec
    DBC loading (:func:`load_dbc`) and E2E-protected encoding (:class:`E2EEncoder`).
parser
    :class:`CanParser`: per-message counter, CRC, DLC and timeout checks.
enums
    Named values of the DBC's enum signals.
bus
    Bus specs (``socketcan:vcan0``, ``virtual:NAME``, ``embedded:NAME``,
    ``auto:vcan0``) and :func:`open_bus`.
secoc
    SecOC-style MAC and freshness on ``RIG_CONTROL`` (:class:`SecOCSigner`, :class:`SecOCVerifier`).
auth
    The run's secret (key file, ``HIL_BUS_KEY_FILE``/``HIL_BUS_KEY_FD``), derived keys, the broker handshake.
embedded
    The embedded cross-process bus for machines without SocketCAN: the client
    :class:`EmbeddedBus`; by job, :mod:`~hil.can.wire` (records, validity, hello),
    :mod:`~hil.can.broker` (the broker's loop), :mod:`~hil.can.server`
    (:class:`EmbeddedBusServer`) and :mod:`~hil.can.broker_cli` (its process).

See docs/can.md for the frame table and the design.
"""

__all__ = ["E2EEncoder", "CanParser", "load_dbc"]


def __getattr__(name: str):
    # Lazy, so that the embedded-bus broker process (python -m hil.can.embedded) does not
    # pay for importing cantools.
    if name in ("E2EEncoder", "load_dbc"):
        from hil.can import codec

        return getattr(codec, name)
    if name == "CanParser":
        from hil.can.parser import CanParser

        return CanParser
    raise AttributeError(f"module 'hil.can' has no attribute {name!r}")
