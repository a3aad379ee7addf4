"""record_bag in the field: a SIGKILL loses at most --max-loss-s, a full disk stops it cleanly
with what was written readable."""
from __future__ import annotations

import errno
import os
import subprocess
import time
import uuid
from pathlib import Path

import pytest
from conftest import spin_until
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.node import Node
from rclpy.qos import QoSProfile
from test_recovery import VOLTAGES, executable, load_bench, read_all, sample_messages

from polsun_common import bag_storage
from polsun_common.bags import BagError, BagReader, BagWriteError, BagWriter
from polsun_common.recovery import recover
from polsun_msgs.msg import SensorVoltages

RATE_HZ = 1000.0
MAX_LOSS_S = 1.0


# Seven flush intervals and more than a full 1 MiB mcap chunk of recording (5.1 s at 1 kHz):
# what an unflushed writer would lose, some 2 s, twice the bound, is there to be lost.
# bench/record_flush.py --crash runs 30 s.
CRASH_AFTER_S = 7.0


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_sigkill_at_1_khz_loses_at_most_max_loss(storage):
    result = load_bench("record_flush").crash_run(storage, CRASH_AFTER_S, MAX_LOSS_S, RATE_HZ)
    assert result.recover_exit == 0, result.report
    heard = (CRASH_AFTER_S - 2.0) * RATE_HZ  # the head ran and was heard, DDS matching aside
    assert result.sent > heard, result
    assert result.identical, "a recovered message differs from the subscriber's copy"
    assert result.compared > heard  # all but what it missed while DDS matched it
    assert not result.mismatched, f"not the simulation's: cycles {result.mismatched[:10]}"
    assert result.contiguous, "a gap in the recovered cycles"
    assert result.recovered >= result.sent - MAX_LOSS_S * RATE_HZ, result
    assert result.recovered <= result.sent + 0.1 * RATE_HZ  # in flight at the kill, at most


class FakeDisk:
    """Wraps the storage's writes: a disk with `capacity` bytes for the bag's file.

    Cutting the file frees its bytes, as on a real disk; `stays_full` refuses every write
    after the first failure instead (something else takes the freed space).
    """

    def __init__(self, capacity: int, stays_full: bool = False) -> None:
        self.capacity = capacity
        self.stays_full = stays_full
        self.failed = False
        self._real = bag_storage._write_all

    def __call__(self, fd: int, data: memoryview) -> int:
        position = os.lseek(fd, 0, os.SEEK_CUR)
        room = self.capacity - position
        if self.failed and self.stays_full:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        if room < len(data):
            self._real(fd, data[: max(0, room)])  # a short write, then the error
            self.failed = True
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return self._real(fd, data)


@pytest.mark.parametrize("stays_full", [False, True], ids=["room-freed-by-the-cut", "stays-full"])
def test_full_disk_stops_the_mcap_at_the_last_flush_and_keeps_it_readable(tmp_path, monkeypatch,
                                                                          stays_full):
    messages = sample_messages(4000)
    disk = FakeDisk(capacity=300_000, stays_full=stays_full)
    monkeypatch.setattr(bag_storage, "_write_all", disk)
    bag = tmp_path / "field"
    writer = BagWriter(bag, "mcap", max_loss_s=0.2)
    writer.add_topic("voltages", VOLTAGES)
    written = 0
    with pytest.raises(BagWriteError) as failure:
        for k, data in enumerate(messages):
            writer.write("voltages", k * 10**6, data)
            written += 1
    writer.close()  # already closed: nothing more happens
    line = str(failure.value)
    assert str(bag) in line and "No space left on device" in line and "\n" not in line
    kept = failure.value.kept
    # What was flushed before the failure is all kept: at most 0.1 s (100 messages) pending.
    assert written - 100 <= kept <= written
    if stays_full:
        assert "recover_bag" in line
        with pytest.raises(BagError, match="recover_bag"):
            BagReader(bag)
        monkeypatch.setattr(bag_storage, "_write_all", disk._real)
        report = recover(bag, tmp_path / "recovered")
        assert read_all(tmp_path / "recovered") == messages[:kept]
        assert report.bytes_lost == 0  # cut back to a chunk boundary
    else:
        assert "closed, readable" in line
        assert read_all(bag) == messages[:kept]
        with BagReader(bag) as reader:
            assert reader.topics()["/voltages"][1] == kept  # the metadata counts what is there


def _mount_tmpfs(path: Path, size: str) -> bool:
    path.mkdir()
    return subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                          capture_output=True).returncode == 0


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_recorder_on_a_full_disk_exits_1_with_one_error_line_and_error_diagnostics(
        tmp_path, ros_context, executor, storage):
    disk = tmp_path / "disk"
    # Some seconds of the head at 1 kHz, and room for far more than the 500 messages asked for.
    if not _mount_tmpfs(disk, "512k"):
        pytest.skip("cannot mount a tmpfs here (needs root)")
    bench = load_bench("record_flush")
    params = bench.crash_params(tmp_path, RATE_HZ, 30.0)
    probe = Node(f"full_disk_probe_{uuid.uuid4().hex[:8]}", context=ros_context)
    statuses: list[DiagnosticStatus] = []
    probe.create_subscription(
        DiagnosticArray, "/diagnostics",
        lambda a: statuses.extend(s for s in a.status if "recorder" in s.name), 10)
    executor.add_node(probe)

    def errors() -> list[DiagnosticStatus]:
        return [s for s in statuses if s.level == DiagnosticStatus.ERROR]
    bag = disk / "field"
    recorder = subprocess.Popen([executable("polsun_driver", "record_bag"), str(bag), "voltages",
                                 "--storage", storage], stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
    driver = None
    try:
        # The head starts once the recorder's diagnostics reach the probe: its ERROR will too,
        # however long discovery takes on a loaded machine.
        assert spin_until(executor, lambda: bool(statuses) or recorder.poll() is not None, 60.0)
        assert recorder.poll() is None, recorder.communicate()
        driver = subprocess.Popen([executable("polsun_driver", "driver"), "--ros-args",
                                   "--params-file", str(params)], stdout=subprocess.DEVNULL,
                                  stderr=subprocess.DEVNULL)
        assert spin_until(executor, lambda: recorder.poll() is not None, 60.0)
        spin_until(executor, lambda: bool(errors()), 3.0)
        stdout, stderr = recorder.communicate(timeout=10)
    finally:
        bench.stop(recorder, *([driver] if driver is not None else []))
        probe.destroy_node()
    try:
        assert recorder.returncode == 1, stderr
        assert "Traceback" not in stderr + stdout
        error_lines = [line for line in stderr.splitlines() if "ERROR" in line]
        assert len(error_lines) == 1 and str(bag) in error_lines[0], stderr
        assert "No space left on device" in error_lines[0] or "full" in error_lines[0], stderr
        assert errors() and str(bag) in errors()[0].message
        # What was written stays readable: by the readers, or by recover_bag when the disk
        # had no room left for the index.
        if "recover_bag" in error_lines[0]:
            recover(bag, tmp_path / "recovered")
            kept = read_all(tmp_path / "recovered")
        else:
            kept = read_all(bag)
        assert len(kept) > 500
        assert f"{len(kept)} messages in {bag}" in stdout
    finally:
        time.sleep(0.2)
        subprocess.run(["umount", str(disk)], check=False)


def test_a_topic_gone_quiet_is_flushed_by_the_timer_and_survives_a_sigkill(tmp_path, ros_context,
                                                                             executor):
    bag = tmp_path / "field"
    recorder = subprocess.Popen([executable("polsun_driver", "record_bag"), str(bag), "voltages",
                                 "--max-loss-s", "0.4"], stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
    node = Node("quiet_publisher", context=ros_context)
    executor.add_node(node)
    try:
        publisher = node.create_publisher(SensorVoltages, "voltages", QoSProfile(depth=100))
        assert spin_until(executor, lambda: publisher.get_subscription_count() > 0, 20.0)
        # The publisher sees the recorder before the recorder's reader has matched it back;
        # volatile samples sent in between are lost. Let discovery settle on both sides.
        time.sleep(1.0)
        for cycle in range(50):  # all within a few ms: no write comes late enough to flush
            publisher.publish(SensorVoltages(cycle=cycle))
        assert publisher.wait_for_all_acked()
        time.sleep(1.0)  # > 0.4 s: the recorder's timer has flushed them
        recorder.kill()
        recorder.communicate(timeout=10)
    finally:
        if recorder.poll() is None:
            recorder.kill()
        node.destroy_node()
    recover(bag, tmp_path / "recovered")
    assert len(read_all(tmp_path / "recovered")) == 50
