"""The broker survives any byte stream, forwards only valid frames, counts the rest, and admits only key holders."""

import os
import random
import socket
import struct
import time

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hil.can import auth
from hil.can import wire as W
from hil.can.bus import open_bus, parse_bus_spec
from hil.can.embedded import EmbeddedBus, EmbeddedBusError, EmbeddedBusServer
from hil.errors import BusError, BusSpecError, ConfigError

SECRET = b"an example secret, 32 bytes long"


def rec(arb=0x100, flags=0, dlc=8, data=bytes(8), n=None):
    n = len(data) if n is None else n
    return W.HEADER.pack(0.0, arb, flags, dlc, n) + data


def raw_client(address, channel="vcan0"):
    family, addr = W.parse_address(address)
    s = socket.socket(family, socket.SOCK_STREAM)
    s.connect(addr)
    s.sendall(f"HILCAN1 {channel} 0\n".encode())
    assert s.recv(3) == b"OK\n"
    return s


def drain(bus, timeout=0.5):
    out = []
    msg = bus.recv(timeout)
    while msg is not None:
        out.append(msg)
        msg = bus.recv(timeout)
    return out


@pytest.mark.parametrize("record, reason", [
    (rec(data=bytes(9), dlc=9), "classic_length"),
    (rec(data=bytes(65), dlc=65, flags=W.F_FD), "oversize"),
    (rec(data=bytes(255), dlc=255), "oversize"),
    (rec(dlc=7), "dlc_mismatch"),
    (rec(flags=W.F_RTR, data=b"\x01", dlc=1), "dlc_mismatch"),
    (rec(flags=0x40), "bad_flags"),
    (rec(flags=W.F_BRS), "bad_flags"),
    (rec(flags=W.F_FD | W.F_RTR, data=b"", dlc=0), "bad_flags"),
    (rec(arb=0x800), "bad_id"),
    (rec(arb=0x20000000, flags=W.F_EXT), "bad_id"),
    (rec(flags=W.F_FD, data=bytes(10), dlc=10), "fd_length"),
])
def test_invalid_records_are_dropped_counted_and_never_reach_a_peer(record, reason):
    with EmbeddedBusServer(in_process=True) as srv:
        rx = EmbeddedBus("vcan0", address=srv.address)
        tx = raw_client(srv.address)
        tx.sendall(record + rec(data=b"\x01" * 8))  # the valid record after it still arrives
        got = drain(rx)
        assert [bytes(m.data) for m in got] == [b"\x01" * 8]
        stats = srv.stats()
        assert stats["rejected"] == {reason: 1} and stats["frames_in"] == 1
        tx.close()
        rx.shutdown()


def test_valid_edge_frames_pass():
    assert W.check_record(0x7FF, 0, 8, 8) is None
    assert W.check_record(0x1FFFFFFF, W.F_EXT, 0, 0) is None
    assert W.check_record(0x123, W.F_FD | W.F_BRS | W.F_ESI, 64, 64) is None
    assert W.check_record(0x123, W.F_RTR, 8, 0) is None
    assert W.check_record(0, W.F_ERR, 8, 8) is None


def test_a_client_sending_garbage_is_cut_off_and_the_others_are_unaffected():
    with EmbeddedBusServer(in_process=True, max_rejects=100) as srv:
        a, b = EmbeddedBus("vcan0", address=srv.address), EmbeddedBus("vcan0", address=srv.address)
        bad = raw_client(srv.address)
        bad.sendall(rec(dlc=3) * 150)
        deadline = time.monotonic() + 10
        while srv.stats()["clients_cut_off"] == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        stats = srv.stats()
        assert stats["clients_cut_off"] == 1 and stats["rejected"]["dlc_mismatch"] == 100
        assert bad.recv(100) in (b"",)  # closed
        a.send(can.Message(arbitration_id=0x10, data=b"ok", is_extended_id=False))
        assert b.recv(2.0).data == b"ok"
        assert [c["why"] for c in stats["clients"]] == ["cut off after 100 invalid records"]
        for x in (a, b):
            x.shutdown()


_FUZZ = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


@pytest.fixture(scope="module")
def fuzz_server():
    with EmbeddedBusServer(in_process=True, max_rejects=10**9) as srv:
        yield srv


@_FUZZ
@given(blob=st.binary(max_size=3000), hello=st.booleans())
def test_fuzz_any_byte_stream_leaves_the_broker_serving_and_peers_see_only_valid_frames(fuzz_server, blob, hello):
    srv = fuzz_server
    peer = EmbeddedBus("vcan0", address=srv.address)
    family, addr = W.parse_address(srv.address)
    s = socket.socket(family, socket.SOCK_STREAM)
    s.connect(addr)
    if hello:
        s.sendall(b"HILCAN1 vcan0 0\n")
        s.recv(3)
    s.sendall(blob)
    s.close()
    probe = EmbeddedBus("vcan0", address=srv.address)
    probe.send(can.Message(arbitration_id=0x42, data=b"alive", is_extended_id=False))
    msg = peer.recv(5.0)
    while msg is not None and msg.data != b"alive":
        assert W.check_record(msg.arbitration_id, W.pack_flags(msg), msg.dlc, len(msg.data)) is None
        msg = peer.recv(5.0)
    assert msg is not None
    probe.shutdown()
    peer.shutdown()
    assert srv.running


def test_random_records_every_one_forwarded_or_counted():
    rng = random.Random(11)
    records, valid = [], 0
    for _ in range(3000):
        flags = rng.choice([0, 0, W.F_EXT, W.F_FD, W.F_RTR, rng.getrandbits(8)])
        n = rng.choice([0, 3, 8, 8, 9, 12, 64, 65, rng.getrandbits(8)])
        dlc = n if rng.random() < 0.7 else rng.getrandbits(8)
        arb = rng.choice([0x100, 0x7FF, 0x800, rng.getrandbits(32)])
        records.append(rec(arb, flags, dlc, bytes(n)))
        valid += W.check_record(arb, flags, dlc, n) is None
    with EmbeddedBusServer(in_process=True, max_rejects=10**9) as srv:
        rx = EmbeddedBus("vcan0", address=srv.address)
        tx = raw_client(srv.address)
        tx.sendall(b"".join(records))
        got = drain(rx)
        stats = srv.stats()
        tx.close()
        rx.shutdown()
    assert len(got) == valid == stats["frames_in"]
    assert stats["rejected_total"] == 3000 - valid


# -- authentication -------------------------------------------------------------------------


@pytest.fixture
def keyfile(tmp_path):
    p = tmp_path / "run.key"
    auth.write_key_file(p, SECRET)
    return p


def test_key_file_rules(tmp_path, keyfile):
    assert oct(os.stat(keyfile).st_mode & 0o777) == "0o600"
    assert auth.read_key_file(keyfile) == SECRET
    with pytest.raises(ConfigError, match="exists|File exists"):
        auth.write_key_file(keyfile)
    os.chmod(keyfile, 0o644)
    with pytest.raises(ConfigError, match="chmod 600"):
        auth.read_key_file(keyfile)
    short = tmp_path / "short.key"
    with pytest.raises(ConfigError, match="at least"):
        auth.write_key_file(short, b"abc")
    with pytest.raises(ConfigError):
        auth.read_key_file(tmp_path / "missing.key")
    assert auth.load_secret(environ={}) is None
    r, w = os.pipe()
    os.write(w, SECRET + b"\n")
    os.close(w)
    assert auth.load_secret(environ={auth.KEY_FD_ENV: str(r)}) == SECRET
    assert auth.read_key_fd(r) == SECRET  # cached: a pipe is read once
    os.close(r)


def test_with_a_key_only_key_holders_join(keyfile):
    with EmbeddedBusServer(in_process=True, key_file=keyfile) as srv:
        assert srv.authenticated
        a = EmbeddedBus("vcan0", address=srv.address, key_file=keyfile)
        b = EmbeddedBus("vcan0", address=srv.address, key=SECRET)
        assert a.authenticated and b.authenticated
        with pytest.raises(BusError, match="requires the run's key"):
            EmbeddedBus("vcan0", address=srv.address, key=b"")
        with pytest.raises(BusError, match="failed to prove"):
            EmbeddedBus("vcan0", address=srv.address, key=b"a wrong secret of enough length")
        raw = socket.create_connection(W.parse_address(srv.address)[1])
        raw.sendall(b"HILCAN1 vcan0 0\n")  # the open hello: refused
        assert raw.recv(100).startswith(b"DENIED")
        raw.close()
        a.send(can.Message(arbitration_id=0x10, data=b"x", is_extended_id=False))
        assert b.recv(2.0).data == b"x"
        stats = srv.stats()
        assert stats["clients_joined"] == 2 and stats["auth_failures"] == 3
        a.shutdown()
        b.shutdown()


def test_a_client_with_a_key_refuses_an_open_broker_and_spec_key_option(keyfile):
    with EmbeddedBusServer(in_process=True, key=b"") as srv:
        assert not srv.authenticated
        with pytest.raises(BusError, match="open"):
            EmbeddedBus("vcan0", address=srv.address, key=SECRET)
        EmbeddedBus("vcan0", address=srv.address).shutdown()
    spec = parse_bus_spec(f"embedded:vcan0@127.0.0.1:5?key={keyfile}")
    assert spec.key_file == str(keyfile) and str(spec).endswith(f"?key={keyfile}")
    for bad in ("socketcan:vcan0?key=x", "embedded:vcan0?foo=1", "embedded:vcan0?key="):
        with pytest.raises(BusSpecError):
            parse_bus_spec(bad)
    with EmbeddedBusServer(key_file=keyfile) as srv:  # in its own process, the key through a pipe
        assert srv.authenticated
        bus = open_bus(f"embedded:vcan1@{srv.address}?key={keyfile}")
        bus.shutdown()
        with pytest.raises(BusError):
            open_bus(f"embedded:vcan1@{srv.address}")
        stats = srv.stats()
        assert stats["clients_joined"] == 1 and stats["auth_failures"] == 1
    assert srv.final_stats["clients_joined"] == 1


def test_a_silent_connection_times_out(keyfile):
    with EmbeddedBusServer(in_process=True, hello_timeout_s=0.2) as srv:
        s = socket.create_connection(W.parse_address(srv.address)[1])
        s.settimeout(5)
        assert s.recv(10) == b""
        assert srv.stats()["hello_failures"] == 1


# -- peers and death ------------------------------------------------------------------------


def test_a_client_never_gets_its_own_frames_unless_asked():
    # what the nodes' second-sender check relies on (as on SocketCAN without receive_own_messages)
    with EmbeddedBusServer(in_process=True) as srv:
        a, b = EmbeddedBus("vcan0", address=srv.address), EmbeddedBus("vcan0", address=srv.address)
        for i in range(50):
            a.send(can.Message(arbitration_id=0x100, data=bytes([i]), is_extended_id=False))
        assert len(drain(b)) == 50 and a.recv(0.3) is None
        a.shutdown()
        b.shutdown()


def test_broker_death_is_one_bus_error_for_the_clients():
    srv = EmbeddedBusServer().start()
    bus = EmbeddedBus("vcan0", address=srv.address)
    os.kill(srv.pid, 9)
    srv._proc.wait(10)
    with pytest.raises(EmbeddedBusError) as info:
        for _ in range(3):
            bus.recv(2.0)
            bus.send(can.Message(arbitration_id=1, data=b"", is_extended_id=False))
    assert isinstance(info.value, BusError) and isinstance(info.value, can.CanOperationError)
    assert "\n" not in str(info.value) and "broker" in str(info.value)
    bus.shutdown()
    srv.stop()
    with pytest.raises(EmbeddedBusError, match="not a valid CAN frame"):
        with EmbeddedBusServer(in_process=True) as s2:
            b2 = EmbeddedBus("vcan0", address=s2.address)
            try:
                b2.send(can.Message(arbitration_id=0x100, data=bytes(8), dlc=8, is_extended_id=False, is_fd=False,
                                    check=False, bitrate_switch=True))
            finally:
                b2.shutdown()


def test_a_broker_killed_is_seen_to_have_exited_and_a_running_one_is_not():
    # hil run names the broker, not "the bus", when the bus is lost and the broker's process exits
    # within the wait: a client sees its sockets close before the parent can reap it.
    import signal

    with EmbeddedBusServer() as server:
        t0 = time.monotonic()
        assert not server.exited_within(0.2)
        assert time.monotonic() - t0 >= 0.2
        os.kill(server.pid, signal.SIGKILL)
        assert server.exited_within(30.0) and not server.running
