"""End-to-end protection: CRC8 SAE J1850 and AUTOSAR E2E Profile 1.

The rig protects every frame with an alive counter and a CRC8 in the layout
of AUTOSAR E2E Profile 1, variant 1A (``E2E_P01_DATAID_BOTH``):

* byte 0 (bit offset 0) holds the CRC8,
* the low nibble of byte 1 (bit offset 8) holds the alive counter,
* the 16-bit Data ID is never transmitted; both of its bytes, low byte
  first, enter the CRC ("implicit" Data ID), which catches a frame that
  arrives under the wrong identity (masquerading).

CRC (AUTOSAR SWS CRC Library, ``Crc_CalculateCRC8``): polynomial 0x1D,
start value 0xFF, final XOR 0xFF, no reflection (CRC-8/SAE-J1850, check value
of ``b"123456789"`` = 0x4B).

Profile 1 chains that routine over ``DataID low byte, DataID high byte, the
data bytes except the CRC byte``, calling it with start value 0xFF and
``IsFirstCall = FALSE`` and XOR-ing the result once more with 0xFF. Because
the library XORs the start value and the result with 0xFF itself, the net
effect is a plain CRC register that starts at 0x00 and has no final XOR;
:func:`p01_crc` implements exactly that chain so that the correspondence to
the specification stays visible.

Alive counter (Profile 1): values 0..14, incremented by one per sent frame and
wrapping 14 -> 0; the value 15 is invalid.

The other Data ID modes (``ALT``, ``LOW``, ``NIBBLE``) are implemented for
completeness and tested against the same published examples; the rig uses
``BOTH``.
"""

from __future__ import annotations

from enum import IntEnum

__all__ = [
    "COUNTER_MODULO",
    "COUNTER_MAX",
    "DataIdMode",
    "crc8_sae_j1850",
    "p01_crc",
    "p01_check",
    "counter_next",
    "counter_delta",
    "sequence_check",
]

#: Number of distinct valid alive-counter values in Profile 1 (0..14).
COUNTER_MODULO = 15
#: Largest valid alive-counter value in Profile 1 (15 is invalid).
COUNTER_MAX = 14

_POLY = 0x1D
_XOR_VALUE = 0xFF


def _make_table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        reg = byte
        for _ in range(8):
            reg = ((reg << 1) ^ poly) & 0xFF if reg & 0x80 else (reg << 1) & 0xFF
        table.append(reg)
    return tuple(table)


_TABLE = _make_table(_POLY)


class DataIdMode(IntEnum):
    """How the 16-bit Data ID enters the Profile 1 CRC (``E2E_P01DataIDMode``)."""

    BOTH = 0  #: both bytes, low byte first (variant 1A; the rig's choice)
    ALT = 1  #: low byte for even counters, high byte for odd counters (1B)
    LOW = 2  #: low byte only (8-bit Data IDs)
    NIBBLE = 3  #: low byte implicit, high byte's low nibble sent in the data (1C)


def crc8_sae_j1850(data: bytes, start_value: int = 0xFF, first_call: bool = True) -> int:
    """CRC-8/SAE-J1850 with the semantics of AUTOSAR ``Crc_CalculateCRC8``.

    Parameters
    ----------
    data
        Bytes to checksum.
    start_value
        Result of the previous call when chaining (``first_call=False``);
        ignored on a first call.
    first_call
        ``True`` starts the register at 0xFF; ``False`` starts it at
        ``start_value ^ 0xFF`` (undoing the previous call's final XOR).

    Returns
    -------
    int
        The CRC (0..255), already XOR-ed with 0xFF.
    """
    reg = 0xFF if first_call else (start_value ^ _XOR_VALUE) & 0xFF
    table = _TABLE
    for byte in data:
        reg = table[reg ^ byte]
    return reg ^ _XOR_VALUE


def _data_id_bytes(data_id: int, mode: DataIdMode, counter: int) -> bytes:
    low, high = data_id & 0xFF, (data_id >> 8) & 0xFF
    if mode is DataIdMode.BOTH:
        return bytes((low, high))
    if mode is DataIdMode.LOW:
        return bytes((low,))
    if mode is DataIdMode.ALT:
        return bytes((low,)) if counter % 2 == 0 else bytes((high,))
    # NIBBLE: the high byte's low nibble travels explicitly in the data, so
    # the implicit part is the low byte followed by a zero byte.
    return bytes((low, 0))


def p01_crc(
    data: bytes,
    data_id: int,
    *,
    crc_offset_bits: int = 0,
    counter_offset_bits: int = 8,
    mode: DataIdMode = DataIdMode.BOTH,
) -> int:
    """Profile 1 CRC of a frame payload (the value its CRC byte must hold).

    Parameters
    ----------
    data
        The whole payload (e.g. the 8 bytes of a classic CAN frame) including
        the CRC byte, whose content is ignored.
    data_id
        The 16-bit Data ID (0..65535) of the message.
    crc_offset_bits
        Bit offset of the CRC byte (a multiple of 8; Profile 1 default 0).
    counter_offset_bits
        Bit offset of the 4-bit alive counter (a multiple of 4; default 8);
        only ``ALT`` mode reads it.
    mode
        Data ID inclusion mode.

    Returns
    -------
    int
        CRC value 0..255.

    Raises
    ------
    ValueError
        If an offset lies outside ``data`` or the CRC offset is not byte
        aligned (a programming error, not a bad frame).
    """
    if crc_offset_bits % 8 or not 0 <= crc_offset_bits // 8 < len(data):
        raise ValueError(f"CRC offset {crc_offset_bits} bit is not a byte of a {len(data)}-byte payload")
    counter = _read_nibble(data, counter_offset_bits)
    crc_byte = crc_offset_bits // 8
    mode = DataIdMode(mode)
    # The chain of PRS_E2E / SWS E2E Library E2E_P01 "compute CRC".
    crc = crc8_sae_j1850(_data_id_bytes(data_id, mode, counter), 0xFF, first_call=False)
    if crc_byte > 0:
        crc = crc8_sae_j1850(data[:crc_byte], crc, first_call=False)
    if crc_byte + 1 < len(data):
        crc = crc8_sae_j1850(data[crc_byte + 1 :], crc, first_call=False)
    return crc ^ _XOR_VALUE


def p01_check(
    data: bytes,
    data_id: int,
    *,
    crc_offset_bits: int = 0,
    counter_offset_bits: int = 8,
    mode: DataIdMode = DataIdMode.BOTH,
) -> bool:
    """Whether a payload's CRC byte matches its Profile 1 CRC.

    Parameters are those of :func:`p01_crc`. A payload too short to hold the
    CRC byte and counter nibble is reported as not matching, never raised.
    """
    if len(data) * 8 < max(crc_offset_bits + 8, counter_offset_bits + 4):
        return False
    return data[crc_offset_bits // 8] == p01_crc(
        data,
        data_id,
        crc_offset_bits=crc_offset_bits,
        counter_offset_bits=counter_offset_bits,
        mode=mode,
    )


def _read_nibble(data: bytes, offset_bits: int) -> int:
    if offset_bits % 4 or not 0 <= offset_bits // 8 < len(data):
        raise ValueError(f"counter offset {offset_bits} bit is not a nibble of a {len(data)}-byte payload")
    byte = data[offset_bits // 8]
    return (byte >> 4) & 0x0F if offset_bits % 8 else byte & 0x0F


def counter_next(counter: int) -> int:
    """The alive counter following ``counter`` (0..14, wrapping 14 -> 0)."""
    return (counter + 1) % COUNTER_MODULO


def counter_delta(previous: int, current: int) -> int:
    """Profile 1 counter distance ``(current - previous) mod 15``.

    0 means a repeated frame, 1 the next frame, ``k > 1`` that ``k - 1``
    frames were lost (or that the frame is out of sequence).
    """
    return (current - previous) % COUNTER_MODULO


def sequence_check(reference: int | None, counter: int, max_delta: int) -> tuple[str | None, int]:
    """The Profile 1 sequence rule a receiver applies to a valid-CRC frame's alive counter.

    Parameters
    ----------
    reference
        The counter of the last accepted frame (or the last jumped-to value); ``None``
        for the first frame or the first after a timeout (Profile 1 ``INITIAL``: accepted
        whatever its counter).
    counter
        The frame's counter (0..14).
    max_delta
        Largest accepted step (1..14).

    Returns
    -------
    (reject_reason, lost)
        ``(None, delta - 1)`` when accepted (``delta - 1`` frames inferred lost),
        ``("stale_counter", 0)`` for a repetition, ``("counter_jump", 0)`` for a step
        beyond ``max_delta`` (the receiver then takes ``counter`` as its new reference).
    """
    if reference is None:
        return None, 0
    delta = counter_delta(reference, counter)
    if delta == 0:
        return "stale_counter", 0
    if delta > max_delta:
        return "counter_jump", 0
    return None, delta - 1
