"""recover_bag: a cut or damaged mcap and a sqlite3 bag without metadata.yaml give back every
intact message; process_bag and play_bag refuse an unfinished recording in one line."""
from __future__ import annotations

import random
import shutil
import subprocess
from pathlib import Path
from types import ModuleType

import pytest
from ament_index_python.packages import get_package_prefix
from conftest import load_script

from polsun_common.bags import BagError, BagReader, BagWriter
from polsun_common.recovery import recover

CONFIG = Path(__file__).resolve().parents[2] / "config" / "polsun.yaml"
VOLTAGES = "polsun_msgs/msg/SensorVoltages"
COUNT = 3000


def executable(package: str, name: str) -> str:
    return str(Path(get_package_prefix(package)) / "lib" / package / name)


def load_bench(name: str) -> ModuleType:
    """A bench/ script as a module."""
    return load_script(f"bench/{name}.py")


def sample_messages(count: int) -> list[bytes]:
    return load_bench("record_flush").sample_messages(count)


@pytest.fixture(scope="module")
def messages() -> list[bytes]:
    return sample_messages(COUNT)


def write_bag(path: Path, messages: list[bytes], storage: str = "mcap",
              max_loss_s: float | None = 0.2) -> Path:
    """1 ms of log time per message; max_loss_s 0.2 gives chunks of 100 messages."""
    with BagWriter(path, storage, max_loss_s=max_loss_s) as writer:
        writer.add_topic("voltages", VOLTAGES)
        writer.add_topic("empty_topic", VOLTAGES)
        for k, data in enumerate(messages):
            writer.write("voltages", 10**9 + k * 10**6, data)
    return path


def read_all(path: Path) -> list[bytes]:
    with BagReader(path) as reader:
        return [data for _, _, _, data in reader.messages(["/voltages"])]


def complete_before(raw: bytes, messages: list[bytes], cut: int) -> list[bytes]:
    """The oracle: messages whose bytes lie wholly before the cut in the original file.

    The chunks are uncompressed, so each message's serialized bytes appear verbatim, in order.
    """
    kept, position = [], 0
    for data in messages:
        position = raw.index(data, position) + len(data)
        if position > cut:
            break
        kept.append(data)
    return kept


@pytest.mark.parametrize("max_loss_s", [0.2, None], ids=["flushed-chunks", "1MiB-chunks"])
def test_cut_at_20_random_offsets_recovers_everything_before_the_cut(tmp_path, messages,
                                                                     max_loss_s):
    bag = write_bag(tmp_path / "whole", messages, max_loss_s=max_loss_s)
    raw = (bag / "whole.mcap").read_bytes()
    rng = random.Random(16)
    for n, cut in enumerate(sorted(rng.randrange(1, len(raw)) for _ in range(20))):
        cut_bag = tmp_path / f"cut{n}"
        cut_bag.mkdir()
        (cut_bag / "cut.mcap").write_bytes(raw[:cut])
        report = recover(cut_bag, tmp_path / f"recovered{n}")
        expected = complete_before(raw, messages, cut)
        assert read_all(tmp_path / f"recovered{n}") == expected, f"cut at {cut} of {len(raw)}"
        assert report.topics.get("/voltages", None) is None or \
            report.topics["/voltages"].messages == len(expected)
        assert 0 <= report.bytes_lost < len(raw) - 8
        assert report.problems, "a cut file is reported as cut"


def test_whole_bag_is_recovered_whole_with_its_definitions(tmp_path, messages):
    bag = write_bag(tmp_path / "whole", messages)
    report = recover(bag, tmp_path / "copy")
    assert read_all(tmp_path / "copy") == messages
    assert report.bytes_lost == 0 and report.problems == []
    with BagReader(bag) as original, BagReader(tmp_path / "copy") as copy:
        assert copy.topics() == original.topics()  # the topic without messages too
        before = {c.topic: (c.msgdef, c.digest) for c in original._reader.connections}
        after = {c.topic: (c.msgdef, c.digest) for c in copy._reader.connections}
    assert after == before  # definitions copied, type hashes recomputed equal


def test_damage_in_the_middle_loses_only_the_damaged_chunks(tmp_path, messages):
    from mcap.reader import make_reader
    bag = write_bag(tmp_path / "damaged", messages)
    data = bag / "damaged.mcap"
    original = data.read_bytes()
    with data.open("rb") as file:  # the index of the whole file, to know where chunks start
        chunk_starts = sorted(c.chunk_start_offset
                              for c in make_reader(file).get_summary().chunk_indexes)
    start, end = len(original) // 3, len(original) // 3 + 5000  # ~1/4 of a chunk of garbage
    raw = bytearray(original)
    raw[start:end] = random.Random(3).randbytes(end - start)
    data.write_bytes(bytes(raw))
    (bag / "metadata.yaml").unlink()
    report = recover(bag, tmp_path / "recovered")
    recovered = read_all(tmp_path / "recovered")
    before = complete_before(original, messages, start)
    next_chunk = min(s for s in chunk_starts if s >= end)
    after = [m for m in messages if original.find(m, next_chunk) >= 0]
    assert recovered[:len(before)] == before
    assert recovered[len(recovered) - len(after):] == after  # in order, byte-identical
    assert len(after) > len(messages) // 2
    # Nothing else but messages from the damaged chunk's intact start.
    assert set(recovered) <= set(messages)
    assert report.bytes_lost > 0 and any("byte" in p for p in report.problems)


def test_sqlite3_bag_without_metadata_is_recovered(tmp_path, messages):
    bag = write_bag(tmp_path / "field", messages, storage="sqlite3")
    (bag / "metadata.yaml").unlink()
    with pytest.raises(BagError, match="recover_bag"):
        BagReader(bag)
    report = recover(bag, tmp_path / "recovered")
    assert read_all(tmp_path / "recovered") == messages
    assert report.topics["/voltages"].messages == COUNT
    assert (bag / "field.db3").exists() and not (bag / "metadata.yaml").exists()  # untouched


@pytest.mark.parametrize("tool", ["play_bag", "process_bag"])
def test_tools_refuse_an_unfinished_recording_in_one_line_naming_recover_bag(tmp_path, messages,
                                                                              tool):
    bag = write_bag(tmp_path / "field", messages[:500])
    (bag / "metadata.yaml").unlink()
    mcap = bag / "field.mcap"
    mcap.write_bytes(mcap.read_bytes()[:-2000])  # no footer either
    package = "polsun_driver" if tool == "play_bag" else "polsun_estimator"
    extra = ["out", "--params-file", str(CONFIG)] if tool == "process_bag" else []
    result = subprocess.run([executable(package, tool), str(bag), *extra], cwd=tmp_path,
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 1
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "recover_bag" in lines[0] and str(bag) in lines[0], result.stderr


def test_recover_bag_reports_and_exits_3_when_something_was_cut(tmp_path, messages):
    bag = write_bag(tmp_path / "field", messages)
    mcap = bag / "field.mcap"
    raw = mcap.read_bytes()
    mcap.write_bytes(raw[:len(raw) // 2])
    result = subprocess.run([executable("polsun_driver", "recover_bag"), str(bag),
                             str(tmp_path / "out")], capture_output=True, text=True, timeout=60)
    assert result.returncode == 3, result.stderr
    recovered = len(read_all(tmp_path / "out"))
    assert f"{recovered} messages recovered" in result.stdout
    assert f"/voltages ({VOLTAGES}): {recovered} messages" in result.stdout
    assert "bytes lost" in result.stdout and "cut or damaged at byte" in result.stdout
    whole = subprocess.run([executable("polsun_driver", "recover_bag"), str(tmp_path / "out"),
                            str(tmp_path / "again")], capture_output=True, text=True, timeout=60)
    assert whole.returncode == 0 and "nothing was cut" in whole.stdout


def test_recover_bag_refuses_what_is_not_a_bag(tmp_path):
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap at all")
    result = subprocess.run([executable("polsun_driver", "recover_bag"),
                             str(tmp_path / "junk.mcap"), str(tmp_path / "out")],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 1
    assert "junk.mcap" in result.stderr and "Traceback" not in result.stderr
    shutil.rmtree(tmp_path / "out", ignore_errors=True)
