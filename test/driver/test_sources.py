"""Frame sources: virtual bus, log replay equal to the live run, damaged logs, the simulator."""
from __future__ import annotations

import ctypes
import errno
import math
import sys
import threading
import time
import uuid
from pathlib import Path

import can
import pytest

from polsun_core.head import ChannelStatus
from polsun_driver.can_protocol import HeadProtocol
from polsun_driver.cycle_assembly import CycleAssembler
from polsun_driver.errors import (
    LogCorrupted,
    SourceError,
    SourceFailed,
    SourceMisconfigured,
    SourceUnavailable,
)
from polsun_driver.sources import (
    CanSource,
    LogSource,
    SimSource,
    head_filters,
    open_source,
    permanent_bus_error,
)

DBC = Path(__file__).resolve().parents[2] / "config" / "polsun.dbc"
PROTOCOL = HeadProtocol.from_dbc(DBC)
SENSORS = (0, 1, 2, 3, 4, 5)
PERIOD = 0.01
TIMEOUT = 0.005
N_CYCLES = 300  # wraps the counter


def sim_steps(n_cycles=N_CYCLES, t0=1_718_000_000.0):
    """Deterministic head: sensor 5 drops out every 7th cycle, sensor 4 hits the rail, 3 faults."""
    cycle = iter(range(n_cycles))

    def step():
        k = next(cycle, None)
        if k is None:
            return None
        u1 = [0.01 * s + 0.001 * (k % 50) for s in SENSORS]
        u2 = [-0.02 * s - 0.001 * (k % 30) for s in SENSORS]
        if k % 11 == 0:
            u1[4] = 2.3
        if k % 13 == 0:
            u1[3] = math.nan
        present = [not (s == 5 and k % 7 == 0) for s in SENSORS]
        return t0 + k * PERIOD, SENSORS, u1, u2, present

    return step


def run(source, protocol=PROTOCOL):
    """Drive a source to its end the way the node does; returns (frames, cycles, assembler)."""
    asm = CycleAssembler(SENSORS, TIMEOUT)
    frames, cycles = [], []
    while not source.finished:
        msg = source.recv(0.0)
        if msg is not None:
            frames.append(msg)
            cycles += asm.push(protocol.decode(msg))
        cycles += asm.poll(source.now())
    cycles += asm.flush()
    return frames, cycles, asm


def record(path, frames):
    with can.Logger(str(path)) as writer:
        for msg in frames:
            writer.on_message_received(msg)


def same_cycles(a, b, stamp_tol):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert (x.number, x.complete) == (y.number, y.complete)
        assert x.stamp == pytest.approx(y.stamp, abs=stamp_tol)
        for cx, cy in zip(x.channels, y.channels):
            assert (cx.sensor_id, cx.status) == (cy.sensor_id, cy.status)
            assert cx.u1 == pytest.approx(cy.u1, nan_ok=True) and cx.u2 == pytest.approx(cy.u2, nan_ok=True)


@pytest.fixture(scope="module")
def live():
    with SimSource(PROTOCOL, sim_steps()) as source:
        return run(source)


def test_sim_cycles_carry_missing_saturated_invalid(live):
    _, cycles, asm = live
    assert [c.number for c in cycles] == list(range(N_CYCLES))
    by_number = {c.number: c for c in cycles}
    assert by_number[7].channels[5].status is ChannelStatus.MISSING and not by_number[7].complete
    assert by_number[11].channels[4].status is ChannelStatus.SATURATED
    assert by_number[13].channels[3].status is ChannelStatus.INVALID
    assert by_number[1].complete and all(c.status is ChannelStatus.OK for c in by_number[1].channels)
    assert by_number[5].stamp == pytest.approx(1_718_000_000.0 + 5 * PERIOD)
    stats = asm.stats()
    assert stats["cycles_timed_out"] == len(range(0, N_CYCLES, 7))
    assert stats["received"] == stats["accepted"] == N_CYCLES * 6 - len(range(0, N_CYCLES, 7))


@pytest.mark.parametrize(("suffix", "stamp_tol"), [(".log", 1e-5), (".asc", 2e-3), (".blf", 1e-5)])
def test_log_replay_matches_live_bus(live, tmp_path, suffix, stamp_tol):
    frames, cycles, _ = live
    path = tmp_path / f"run{suffix}"
    record(path, frames)
    with open_source("log", PROTOCOL, path=path, playback_rate=0.0) as source:
        replayed_frames, replayed, asm = run(source)
    assert len(replayed_frames) == len(frames)
    same_cycles(replayed, cycles, stamp_tol)
    assert asm.stats()["received"] == len(frames)


def _replay_until_error(path):
    delivered = []
    with LogSource(PROTOCOL, path) as source, pytest.raises(LogCorrupted) as info:
        while not source.finished:
            msg = source.recv(0.0)
            if msg is not None:
                delivered.append(msg)
    assert str(path) in str(info.value) and f"after {info.value.frames_read} frames" in str(info.value)
    assert isinstance(info.value, SourceError)
    return delivered, info.value


def _same_frames(delivered, original):
    assert [(m.arbitration_id, bytes(m.data)) for m in delivered] == [
        (m.arbitration_id, bytes(m.data)) for m in original[: len(delivered)]
    ]


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf"])
def test_truncated_log_raises_after_delivering_the_intact_frames(live, tmp_path, suffix):
    frames = live[0]
    path = tmp_path / f"cut{suffix}"
    record(path, frames)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) * 2 // 3 + 3])
    delivered, error = _replay_until_error(path)
    assert 0 < len(delivered) < len(frames)
    _same_frames(delivered, frames)
    if suffix == ".log":  # one frame per line: exactly the complete lines were read
        assert error.frames_read == len(delivered) == data[: len(data) * 2 // 3 + 3].count(b"\n")


def test_garbled_log_line_raises_after_the_frames_before_it(live, tmp_path):
    frames = live[0]
    path = tmp_path / "garbled.log"
    record(path, frames)
    lines = path.read_bytes().splitlines(keepends=True)
    lines[100] = b"(1718000001.000000) vcan0 this is not a frame\n"
    path.write_bytes(b"".join(lines))
    delivered, error = _replay_until_error(path)
    assert len(delivered) == error.frames_read == 100
    _same_frames(delivered, frames)


def test_garbled_blf_raises(live, tmp_path):
    path = tmp_path / "garbled.blf"
    record(path, live[0])
    data = bytearray(path.read_bytes())
    data[len(data) // 2 : len(data) // 2 + 16] = b"\x55" * 16
    path.write_bytes(bytes(data))
    _replay_until_error(path)


def test_missing_log_is_unavailable(tmp_path):
    with pytest.raises(SourceUnavailable):
        open_source("log", PROTOCOL, path=tmp_path / "nope.log")


def test_log_playback_rate_one_is_real_time(tmp_path):
    frames = [PROTOCOL.encode(0, 0.0, 0.0, k, 0, 100.0 + 0.02 * k) for k in range(11)]
    path = tmp_path / "paced.log"
    record(path, frames)
    with LogSource(PROTOCOL, path, playback_rate=1.0) as source:
        start = time.monotonic()
        nones = 0
        got = 0
        while not source.finished:
            if source.recv(0.001) is None:
                nones += 1
            else:
                got += 1
                assert source.now() == pytest.approx(100.0 + (time.monotonic() - start), abs=0.01)
        elapsed = time.monotonic() - start
    assert got == 11 and nones > 0  # recv honours its timeout while waiting
    assert 0.19 <= elapsed < 0.5


def test_log_source_filters_foreign_frames(tmp_path):
    frames = [
        PROTOCOL.encode(1, 0.0, 0.0, 0, 0, 1.0),
        can.Message(timestamp=1.1, arbitration_id=0x123, data=bytes(8), is_extended_id=False),
        can.Message(timestamp=1.2, arbitration_id=0x301, data=bytes(8), is_extended_id=True),
    ]
    path = tmp_path / "mixed.log"
    record(path, frames)
    with LogSource(PROTOCOL, path) as source:
        got = [source.recv(0) for _ in range(3)]
        assert source.finished and source.frames_read == 3
    assert [m.arbitration_id for m in got if m is not None] == [0x301]


def test_virtual_bus_source_receives_and_filters():
    channel = f"test-{uuid.uuid4().hex}"
    with CanSource(PROTOCOL, interface="virtual", channel=channel) as source, can.Bus(
        interface="virtual", channel=channel
    ) as tx:
        tx.send(PROTOCOL.encode(3, 0.1, 0.2, 1))
        tx.send(can.Message(arbitration_id=0x123, data=bytes(8), is_extended_id=False))
        tx.send(can.Message(arbitration_id=0x303, data=bytes(8), is_extended_id=True))
        tx.send(can.Message(arbitration_id=0x340, data=bytes(8), is_extended_id=False))
        tx.send(PROTOCOL.encode(63, 0.1, 0.2, 1))
        received = []
        while (msg := source.recv(0.05)) is not None:
            received.append(msg)
    assert [m.arbitration_id for m in received] == [0x303, 0x33F]
    assert PROTOCOL.decode(received[0]).u2 == pytest.approx(0.2)
    assert not source.finished


def test_head_filters_are_exact():
    assert head_filters(PROTOCOL.frame_ids) == [{"can_id": 0x300, "can_mask": 0x7C0, "extended": False}]
    filters = head_filters([0x300, 0x301, 0x302, 0x305])
    covered = [i for i in range(0x800) if any((i ^ f["can_id"]) & f["can_mask"] == 0 for f in filters)]
    assert covered == [0x300, 0x301, 0x302, 0x305]


def test_can_errors_map_to_source_errors():
    with pytest.raises(SourceMisconfigured) as error:
        CanSource(PROTOCOL, interface="no-such-interface", channel="x")
    assert error.value.parameter == "can_interface"
    source = CanSource(PROTOCOL, interface="virtual", channel=f"test-{uuid.uuid4().hex}")
    source.close()
    with pytest.raises(SourceFailed):
        source.recv(0)


def test_unknown_source_name():
    with pytest.raises(ValueError, match=r"can, log, sim|'can', 'log', 'sim'"):
        open_source("serial", PROTOCOL)


def test_sim_source_real_time_pacing():
    with open_source("sim", PROTOCOL, step=sim_steps(11), playback_rate=1.0) as source:
        start = time.monotonic()
        _, cycles, _ = run(source)
        elapsed = time.monotonic() - start
    assert len(cycles) == 11
    assert 0.09 <= elapsed < 0.4


def test_sim_source_on_the_wall_clock_delivers_each_frame_at_its_stamp():
    t0 = time.time() + 0.05
    delivered = []
    with open_source("sim", PROTOCOL, step=sim_steps(20, t0=t0), wall_clock=True) as source:
        while not source.finished:
            msg = source.recv(0.01)
            if msg is not None:
                delivered.append((time.time(), msg.timestamp))
    assert len(delivered) == 20 * 6 - len(range(0, 20, 7))
    lateness = [arrived - stamp for arrived, stamp in delivered]
    assert min(lateness) >= 0.0  # never before the head sent it
    assert sorted(lateness)[len(lateness) // 2] < 0.005  # and on time, not batched


@pytest.mark.skipif(sys.platform != "linux", reason="Linux timer slack")
def test_the_wall_clock_sim_source_sleeps_with_the_least_timer_slack_in_its_reading_thread():
    """Its sleeps wake within the scheduler's latency, so the spin before each cycle is short;
    other threads keep theirs."""
    libc = ctypes.CDLL(None)
    get_slack, set_slack = 30, 29  # PR_GET_TIMERSLACK, PR_SET_TIMERSLACK: of the calling thread
    seen = {}
    main_slack = libc.prctl(get_slack, 0, 0, 0, 0)

    def reader():
        libc.prctl(set_slack, 50_000, 0, 0, 0)  # the kernel's default, whatever this thread inherited
        steps = sim_steps(3, t0=time.time() + 0.02)
        with open_source("sim", PROTOCOL, step=steps, wall_clock=True) as source:
            while not source.finished:
                source.recv(0.01)
        seen["after"] = libc.prctl(get_slack, 0, 0, 0, 0)

    thread = threading.Thread(target=reader)
    thread.start()
    thread.join(10)
    assert seen["after"] == 1
    assert libc.prctl(get_slack, 0, 0, 0, 0) == main_slack


def _caused(error: Exception, cause: BaseException) -> Exception:
    """`error` raised from `cause`, as python-can's error_check wraps a backend's failure."""
    try:
        raise error from cause
    except Exception as raised:  # noqa: BLE001 - returning what was raised
        return raised


# What python-can raises when a bus cannot be opened, and whether the driver gives up (the
# parameter named) or retries with back-off (None): the README's table.
OPEN_ERRORS = [
    ("unknown interface type", can.CanInterfaceNotImplementedError('Unknown interface type "x"'),
     "can_interface"),
    ("backend module missing", can.CanInterfaceNotImplementedError("No module named 'usb'"),
     "can_interface"),
    ("backend library missing (neovi)", ImportError("Please install python-ics"), "can_interface"),
    ("backend library missing (kvaser)", NameError("canGetNumberOfChannels"), "can_interface"),
    ("driver library missing (pcan)", OSError("pcanbasic library not found."), "can_interface"),
    ("kernel without SocketCAN", OSError(errno.EAFNOSUPPORT, "Address family not supported"),
     "can_interface"),
    ("no permission", _caused(can.CanInitializationError("x"), PermissionError(errno.EACCES, "x")),
     "can_channel"),
    ("invalid channel name", OSError(errno.EINVAL, "Invalid argument"), "can_channel"),
    ("option rejected", TypeError("unexpected keyword argument 'bitrate'"), "can_channel"),
    ("no such interface yet (can0)", OSError(errno.ENODEV, "No such device"), None),
    ("interface down", OSError(errno.ENETDOWN, "Network is down"), None),
    ("no such tty yet", _caused(can.CanInitializationError("x"),
                                FileNotFoundError(errno.ENOENT, "x")), None),
    ("device busy", OSError(errno.EBUSY, "Device or resource busy"), None),
    ("adapter not found", can.CanInitializationError("No PCAN device found"), None),
    ("server not up (socketcand)", TimeoutError("connect_to_server: Failed"), None),
]


@pytest.mark.parametrize(("error", "parameter"), [(e, p) for _, e, p in OPEN_ERRORS],
                         ids=[name for name, _, _ in OPEN_ERRORS])
def test_permanent_bus_errors_name_a_parameter_transient_ones_none(error, parameter):
    assert permanent_bus_error(error) == parameter


@pytest.mark.parametrize("interface", ["bogus", "socketcan", "gs_usb", "pcan"])
def test_interfaces_that_cannot_open_here_are_configuration_errors(interface):
    # This machine: no SocketCAN in the kernel, no pyusb, no PCAN-Basic library.
    with pytest.raises(SourceMisconfigured) as error:
        CanSource(PROTOCOL, interface=interface, channel="can0")
    assert error.value.parameter == "can_interface" and interface in str(error.value)


def test_a_bus_that_may_appear_later_is_unavailable_not_misconfigured(monkeypatch):
    def no_device(**kwargs):
        raise OSError(errno.ENODEV, "No such device")
    monkeypatch.setattr(can, "Bus", no_device)
    with pytest.raises(SourceUnavailable, match="No such device"):
        CanSource(PROTOCOL, interface="socketcan", channel="can0")
