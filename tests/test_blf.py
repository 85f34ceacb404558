"""candiag's BLF reader against python-can's, frame by frame: files written
by python-can's BLFWriter, files built object by object from python-can's
own structs (the objects its writer does not make), the real BLF from
python-can's tests; and what a broken file reads as (skipped, counted,
the rest read)."""

from __future__ import annotations

import gzip
import io
import json
import random
import subprocess
import sys
import zlib
from collections import Counter
from pathlib import Path

import can
import pytest
from can.io.blf import (
    CAN_ERROR_EXT, CAN_FD_MESSAGE_64, CAN_FD_MSG_64_STRUCT, CAN_MESSAGE, CAN_MESSAGE2, CAN_MSG_EXT,
    CAN_MSG_STRUCT, FILE_HEADER_SIZE, FILE_HEADER_STRUCT, GLOBAL_MARKER, LOG_CONTAINER, LOG_CONTAINER_STRUCT,
    OBJ_HEADER_BASE_STRUCT, OBJ_HEADER_V1_STRUCT, OBJ_HEADER_V2_STRUCT, TIME_ONE_NANS, TIME_TEN_MICS,
    timestamp_to_systemtime,
)

from candiag.buslog.blf import MAX_OBJECT, BLFError, BLFReader
from candiag.cli import main
from candiag.replay import read_log

from .test_replay import ROBOT, robot_bus

DATA = Path(__file__).parent / "data"
T0 = 1_700_000_000.0
FIELDS = ("timestamp", "arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "is_fd",
          "bitrate_switch", "error_state_indicator", "dlc", "channel", "is_rx")


def fields(msg) -> tuple:
    return tuple(getattr(msg, f) for f in FIELDS) + (bytes(msg.data),)


def ours(path) -> tuple[list, list, BLFReader]:
    bad: list = []
    with open(path, "rb") as f:
        reader = BLFReader(f, lambda *a: bad.append(a))
        frames = list(reader)
    return frames, bad, reader


def theirs(path) -> list:
    reader = can.BLFReader(str(path))
    frames = list(reader)
    reader.stop()
    return frames


def assert_same_frames(path) -> list:
    got, bad, _ = ours(path)
    expected = theirs(path)
    assert bad == []
    assert len(got) == len(expected) > 0
    for i, (a, b) in enumerate(zip(got, expected)):
        assert fields(a) == fields(b), i
    return got


def variety(n: int = 3000) -> list[can.Message]:
    """Every kind python-can's writer makes: 11- and 29-bit ids, remote
    frames, error frames (bus-off, controller error-passive), CAN FD with
    and without BRS/ESI, frames sent (not received), two channels, DLC 0."""
    out = []
    for i in range(n):
        k = i % 9
        if k == 0:
            msg = can.Message(arbitration_id=0x123, data=bytes([i % 256]) * (i % 9), is_extended_id=False)
        elif k == 1:
            msg = can.Message(arbitration_id=0x1ABCDEF0 + i % 16, data=i.to_bytes(8, "little"))
        elif k == 2:
            msg = can.Message(arbitration_id=0x602, is_remote_frame=True, dlc=3, is_extended_id=False)
        elif k == 3:
            msg = can.Message(arbitration_id=0x18DAF110, is_remote_frame=True, dlc=0)
        elif k == 4:
            cls, data = (0x040, bytes(8)) if i % 2 else (0x004, bytes([0, 0x20, 0, 0, 0, 0, 0x81, 0x7F]))
            msg = can.Message(arbitration_id=cls, data=data, is_error_frame=True)
        elif k == 5:
            msg = can.Message(arbitration_id=0x321, data=bytes(range(12)), is_fd=True, bitrate_switch=True,
                              is_extended_id=False)
        elif k == 6:
            msg = can.Message(arbitration_id=0x1F0000 + i, data=bytes(range(64)), is_fd=True,
                              error_state_indicator=True)
        elif k == 7:
            msg = can.Message(arbitration_id=0x7E0, data=b"\x02\x10\x03", is_rx=False, is_extended_id=False)
        else:
            msg = can.Message(arbitration_id=0x080, dlc=0, is_extended_id=False)
        msg.timestamp = T0 + i * 0.000137 + (i % 7) * 1e-7
        msg.channel = i % 2
        out.append(msg)
    return out


def file_objects(path) -> list[tuple[int, int]]:
    """(byte, size) of each object of the file itself (its containers)."""
    data = Path(path).read_bytes()
    out, offset = [], FILE_HEADER_SIZE
    while offset < len(data):
        size = OBJ_HEADER_BASE_STRUCT.unpack_from(data, offset)[3]
        out.append((offset, size))
        offset += size + size % 4
    return out


def write_blf(path, messages, **kwargs) -> None:
    writer = can.BLFWriter(str(path), **kwargs)
    for msg in messages:
        writer.on_message_received(msg)
    writer.stop()


@pytest.mark.parametrize("compression_level", [-1, 0], ids=["zlib", "uncompressed"])
@pytest.mark.parametrize("container", [128 * 1024, 1000], ids=["128k", "1000-byte-containers"])
def test_frames_read_as_python_can_reads_them(tmp_path, compression_level, container):
    """Written by python-can's BLFWriter; 1,000-byte containers put objects
    across containers (each a tail carried into the next)."""
    path = tmp_path / "variety.blf"
    messages = variety()
    write_blf(path, messages, compression_level=compression_level, max_container_size=container)
    got = assert_same_frames(path)
    _, _, reader = ours(path)
    assert reader.objects == len(file_objects(path)) and reader.objects > (100 if container == 1000 else 0)
    assert reader.end == can.BLFReader(str(path)).stop_timestamp == pytest.approx(messages[-1].timestamp, abs=1e-3)
    errors = [f for f in got if f.is_error_frame]
    assert [(f.arbitration_id, f.data) for f in errors[:2]] == [
        (0x004, bytes([0, 0x20, 0, 0, 0, 0, 0x81, 0x7F])), (0x040, bytes(8))]  # class and data kept
    assert {f.is_rx for f in got} == {True, False} and {f.channel for f in got} == {0, 1}


# -- files built object by object --------------------------------------------------------
def obj(kind: int, body: bytes, stamp: int, version: int = 1, flags: int = TIME_ONE_NANS) -> bytes:
    """One object as python-can's structs lay it out, padded as its writer pads."""
    header = (OBJ_HEADER_V1_STRUCT if version == 1 else OBJ_HEADER_V2_STRUCT).pack(flags, 0, 0, stamp)
    size = OBJ_HEADER_BASE_STRUCT.size + len(header) + len(body)
    base = OBJ_HEADER_BASE_STRUCT.pack(b"LOBJ", OBJ_HEADER_BASE_STRUCT.size + len(header), version, size, kind)
    return base + header + body + bytes(len(body) % 4)


def can_msg(can_id: int, data: bytes, stamp: int, kind: int = CAN_MESSAGE, **kw) -> bytes:
    return obj(kind, CAN_MSG_STRUCT.pack(1, 0, len(data), can_id, data), stamp, **kw)


def container(objects: bytes, compress: bool = True, method: int | None = None) -> bytes:
    body = zlib.compress(objects) if compress else objects
    method = (2 if compress else 0) if method is None else method
    size = OBJ_HEADER_BASE_STRUCT.size + LOG_CONTAINER_STRUCT.size + len(body)
    return (OBJ_HEADER_BASE_STRUCT.pack(b"LOBJ", OBJ_HEADER_BASE_STRUCT.size, 1, size, LOG_CONTAINER)
            + LOG_CONTAINER_STRUCT.pack(method, len(objects)) + body + bytes(size % 4))


def blf_file(path, containers: list[bytes], start: float = T0, stop: float = T0 + 10.0) -> None:
    header = FILE_HEADER_STRUCT.pack(b"LOGG", FILE_HEADER_SIZE, 5, 0, 0, 0, 2, 6, 8, 1, 0, 0, 0, 0,
                                     *timestamp_to_systemtime(start), *timestamp_to_systemtime(stop))
    path.write_bytes(header + bytes(FILE_HEADER_SIZE - len(header)) + b"".join(containers))


def fd64(can_id: int, data: bytes, stamp: int, valid: int | None = None, flags: int = 0x1000 | 0x2000,
         direction: int = 0) -> bytes:
    valid = len(data) if valid is None else valid
    dlc = can.util.len2dlc(valid)
    body = CAN_FD_MSG_64_STRUCT.pack(2, dlc, valid, 0, can_id, 0, flags, 0, 0, 0, 0, 0, direction, 0, 0)
    return obj(CAN_FD_MESSAGE_64, body + data, stamp)


def test_objects_python_cans_writer_does_not_make_read_as_python_can_reads_them(tmp_path):
    """CAN_MESSAGE2, CAN_FD_MESSAGE_64 (with valid bytes past its data:
    zeros, python-can's issue 1905), version 2 headers, 10 us timestamps,
    nanoseconds past 2**53 (python-can divides in Decimal), padding, and
    objects that are no frame or of an unknown header version between."""
    objects = [
        can_msg(0x100, b"\x01" * 8, 1_000),
        obj(CAN_MESSAGE2, CAN_MSG_STRUCT.pack(1, 0, 8, 0x101, b"\x02" * 8) + bytes(8), 2_001),
        can_msg(0x102 | CAN_MSG_EXT, b"\x03\x04", 3_000_017, version=2),
        can_msg(0x103, b"\x05", 123_457, flags=TIME_TEN_MICS),
        can_msg(0x104, b"\x06" * 8, 2 ** 53 + 12_345),
        can_msg(0x105, b"\x07" * 8, 3 * 2 ** 60 + 1),
        obj(GLOBAL_MARKER, bytes(37), 5_000),  # a marker: no frame, 1 byte of padding after it
        fd64(0x1ABCDE | CAN_MSG_EXT, bytes(range(32)), 6_000),
        fd64(0x106, bytes(range(16)), 7_000, valid=20),  # 20 valid bytes, 16 in the object
        fd64(0x107, b"", 8_000, flags=0x0010, direction=1),  # a remote frame, sent
        obj(CAN_MESSAGE, CAN_MSG_STRUCT.pack(1, 0, 8, 0x108, bytes(8)), 9_000, version=3),  # unknown version
        obj(CAN_ERROR_EXT, bytes(32), 10_000),
        can_msg(0x109, b"\x08" * 3, 11_000),
    ]
    for compress in (True, False):
        path = tmp_path / f"built-{compress}.blf"
        blf_file(path, [container(b"".join(objects[:5]), compress), container(b"".join(objects[5:]), compress)])
        got = assert_same_frames(path)
        assert len(got) == 11
        assert got[7].data == bytes(range(16)) + bytes(4) and got[7].dlc == 20


def test_the_real_blf_from_python_cans_tests():
    """Two CAN_ERROR_EXT objects and an object of a kind neither reader
    takes, in one uncompressed container; the header has no times."""
    got = assert_same_frames(DATA / "test_CanErrorFrameExt.blf")
    assert [(f.is_error_frame, f.arbitration_id, f.is_extended_id, f.dlc, f.data.hex()) for f in got] == \
        [(True, 0x19999999, True, 102, "ccddeeff11223344")] * 2
    _, _, reader = ours(DATA / "test_CanErrorFrameExt.blf")
    assert reader.end is None and reader.objects == 2


def test_an_id_with_can_err_flag_is_an_error_frame(tmp_path):
    """python-can keeps 29 bits of a CAN_MESSAGE's id: SocketCAN's error
    flag (bit 29), as a python-can user logging a raw id writes it, is lost
    there; candiag reads an error frame with its class and data."""
    path = tmp_path / "flag.blf"
    blf_file(path, [container(can_msg(0x20000040 | CAN_MSG_EXT, bytes(8), 1_000)
                              + can_msg(0x40 | CAN_MSG_EXT, bytes(8), 2_000))])
    (flagged, plain), _, _ = ours(path)
    assert (flagged.is_error_frame, flagged.arbitration_id, flagged.data) == (True, 0x40, bytes(8))
    assert not plain.is_error_frame
    assert [m.is_error_frame for m in theirs(path)] == [False, False]


# -- broken files: skipped and counted, the rest read ----------------------------------------
def frames_of(n: int, first: int = 0) -> bytes:
    return b"".join(can_msg(0x200 + i % 8, i.to_bytes(8, "little"), (first + i) * 1_000_000)
                    for i in range(first, first + n))


def read(path):
    log = read_log(str(path))
    frames = list(log)
    return frames, log


def test_a_container_that_does_not_inflate_is_skipped_and_the_next_read(tmp_path):
    broken = bytearray(container(frames_of(10, 10)))
    broken[40:60] = b"\xff" * 20  # inside its zlib stream
    path = tmp_path / "broken.blf"
    blf_file(path, [container(frames_of(10)), bytes(broken), container(frames_of(10, 20))])
    frames, log = read(path)
    assert [int.from_bytes(f.data, "little") for f in frames] == list(range(10)) + list(range(20, 30))
    assert log.skipped == 1 and log.error is None and log.lines == 3
    bad = log.bad[0]
    offset = FILE_HEADER_SIZE + len(container(frames_of(10)))
    assert bad.line == 2 and bad.reason.startswith(f"a container at byte {offset}: does not inflate (")


@pytest.mark.parametrize("what,make,reason", [
    ("an object of size 0", lambda: OBJ_HEADER_BASE_STRUCT.pack(b"LOBJ", 32, 1, 0, CAN_MESSAGE) + bytes(16),
     "an object of 0 bytes at byte 480"),
    ("a size past the bound", lambda: OBJ_HEADER_BASE_STRUCT.pack(b"LOBJ", 32, 1, MAX_OBJECT + 1, 1) + bytes(16),
     f"an object of {MAX_OBJECT + 1} bytes at byte 480"),
    ("a frame too short for its type", lambda: obj(CAN_MESSAGE, bytes(8), 0),
     "an object of type 1 of 40 bytes, too short for its 48 at byte 480"),
    ("garbage between objects", lambda: b"\x00\x01" * 20,
     "no object where one was due at byte 480"),
])
def test_a_broken_object_in_a_container_is_skipped_and_the_rest_read(tmp_path, what, make, reason):
    path = tmp_path / "object.blf"
    blf_file(path, [container(frames_of(10) + make() + frames_of(10, 10)), container(frames_of(5, 20))])
    frames, log = read(path)
    assert [int.from_bytes(f.data, "little") for f in frames] == list(range(25)), what
    assert log.skipped == 1 and log.error is None, (what, log.bad)
    assert log.bad[0].reason == f"{reason} of the container at byte {FILE_HEADER_SIZE}: skipped"


def test_a_container_inflating_past_the_bound_is_skipped_not_inflated(tmp_path):
    path = tmp_path / "bomb.blf"
    bomb = zlib.compress(bytes(MAX_OBJECT + 1), 9)  # 16 KB that would inflate to 16 MB and a byte
    size = OBJ_HEADER_BASE_STRUCT.size + LOG_CONTAINER_STRUCT.size + len(bomb)
    blf_file(path, [OBJ_HEADER_BASE_STRUCT.pack(b"LOBJ", 16, 1, size, LOG_CONTAINER)
                    + LOG_CONTAINER_STRUCT.pack(2, MAX_OBJECT + 1) + bomb + bytes(size % 4),
                    container(frames_of(4))])
    frames, log = read(path)
    assert len(frames) == 4 and log.skipped == 1
    assert log.bad[0].reason == f"a container at byte {FILE_HEADER_SIZE} inflates past {MAX_OBJECT} bytes"


def test_an_unknown_compression_is_skipped_and_reported(tmp_path):
    path = tmp_path / "method.blf"
    blf_file(path, [container(frames_of(3), method=7), container(frames_of(3, 3))])
    frames, log = read(path)
    assert len(frames) == 3 and log.skipped == 1
    assert log.bad[0].reason == f"a container at byte {FILE_HEADER_SIZE}: an unknown compression method 7"


@pytest.mark.parametrize("compress", [True, False], ids=["zlib", "uncompressed"])
def test_a_file_cut_short_reads_what_it_has_and_says_so(tmp_path, compress):
    """A logger killed while writing: the last container is cut off."""
    path = tmp_path / "cut.blf"
    blf_file(path, [container(frames_of(10), compress), container(frames_of(100, 10), False)])
    data = path.read_bytes()
    path.write_bytes(data[:-1000])
    frames, log = read(path)
    kept = [int.from_bytes(f.data, "little") for f in frames]
    assert kept[:10] == list(range(10)) and 10 < len(kept) < 110 and kept == list(range(len(kept)))
    assert log.skipped == 1 and log.error is None
    assert "cut short by the end of the file" in log.bad[0].reason and log.bad[0].line == 2


def test_the_files_objects_losing_their_framing_are_read_on_at_the_next_container(tmp_path):
    path = tmp_path / "framing.blf"
    first = container(frames_of(5))
    blf_file(path, [first, b"JUNK" + bytes(12) + b"LOBJ" + bytes(30), container(frames_of(5, 5))])
    frames, log = read(path)
    assert [int.from_bytes(f.data, "little") for f in frames] == list(range(10)) and log.error is None
    offset = FILE_HEADER_SIZE + len(first)
    assert (log.skipped, log.bad[0].line) == (1, 2)
    assert log.bad[0].reason == f"no object at byte {offset}: 50 bytes skipped to the next container"
    # a container whose size was made larger: what follows its data is read on
    second = bytearray(container(frames_of(5, 5)))
    size = OBJ_HEADER_BASE_STRUCT.unpack_from(second)[3]
    assert size % 4, "the test wants padding after the container, where no object is"
    second[8:12] = (size + 200).to_bytes(4, "little")
    blf_file(path, [first, bytes(second), container(frames_of(5, 10)), container(frames_of(5, 15))])
    frames, log = read(path)
    assert [int.from_bytes(f.data, "little") for f in frames] == list(range(20))
    assert [(b.line, b.reason) for b in log.bad] == [
        (3, f"no object at byte {offset + size}: {size % 4} bytes skipped to the next container")]
    # an uncompressed container whose size took in the next: not read, but said
    third = container(frames_of(5, 5), False)
    size = OBJ_HEADER_BASE_STRUCT.unpack_from(third)[3]
    second = container(frames_of(5, 10))
    third = third[:8] + (size + len(second)).to_bytes(4, "little") + third[12:]
    blf_file(path, [first, third, second])
    frames, log = read(path)
    assert len(frames) == 10
    assert log.bad[0].reason == f"a container inside a container at byte 240 of the container at byte {offset}: skipped"
    # a size out of bounds, and junk to the end of the file
    blf_file(path, [first, OBJ_HEADER_BASE_STRUCT.pack(b"LOBJ", 16, 1, 2 ** 31, LOG_CONTAINER) + bytes(99)])
    frames, log = read(path)
    assert len(frames) == 5
    assert log.bad[0].reason == f"an object of {2 ** 31} bytes at byte {offset}: 115 bytes skipped to the end of the file"


def test_a_broken_file_header_stops_the_reading(tmp_path):
    path = tmp_path / "stop.blf"
    path.write_bytes(b"LOGX" + bytes(200))
    with pytest.raises(BLFError, match="not a BLF file: it starts with b'LOGX'"), open(path, "rb") as f:
        BLFReader(f, lambda *a: None)
    path.write_bytes(b"LOGG" + bytes(20))
    frames, log = read(path)
    assert frames == [] and log.error == f"{path}: broken at record 0: BLFError: a file header cut short " \
                                         "(unpack requires a buffer of 72 bytes)"


def test_mutated_files_are_read_on_or_stop_with_a_blf_error(tmp_path):
    """Bytes changed, cut out and put in anywhere in a file of uncompressed
    1,000-byte containers (the object parser sees every mutation): only
    BLFError ends a reading, and no object is read twice (a size of 0 made
    python-can's reader yield one frame for ever)."""
    rng = random.Random(13)
    path = tmp_path / "clean.blf"
    write_blf(path, variety(300), compression_level=0, max_container_size=1000)
    clean = path.read_bytes()
    outcomes: Counter = Counter()
    for case in range(300):
        data = bytearray(clean)
        for _ in range(rng.randint(1, 6)):
            i = rng.randrange(len(data))
            op = rng.random()
            if op < 0.6:
                data[i] = rng.randrange(256)
            elif op < 0.8:
                del data[i:i + rng.randint(1, 40)]
            else:
                data[i:i] = rng.randbytes(rng.randint(1, 40))
        bad: list = []
        frames = []
        try:
            frames.extend(BLFReader(io.BytesIO(bytes(data)), lambda *a: bad.append(a)))
            outcomes["read, skipping" if bad else "read"] += 1
        except BLFError:
            outcomes["stopped"] += 1
        assert len(frames) <= len(data) // OBJ_HEADER_BASE_STRUCT.size, case
    assert outcomes["read, skipping"] > 200 and outcomes["read"] > 10, outcomes


def test_replay_judges_what_comes_after_a_broken_container(tmp_path, capsys):
    """The drive falls silent at 2.5 s, after a container at about 1 s that
    does not inflate: the skipped container is named, the fault still found."""
    path = tmp_path / "drive.blf"
    write_blf(path, robot_bus(t0=T0, seconds=4.0, drive_until=2.5), max_container_size=4096)
    data = bytearray(path.read_bytes())
    objects = file_objects(path)
    number = len(objects) // 4  # a container at about 1 s
    offset = objects[number - 1][0]
    data[offset + 60:offset + 80] = b"\xff" * 20
    path.write_bytes(bytes(data))
    code = main(["replay", ROBOT, str(path), "--json"])
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    summary = lines[-1]
    assert summary["skipped_lines"] == 1 and summary["read_error"] is None
    assert summary["bad_lines"][0]["line"] == number
    assert summary["bad_lines"][0]["reason"].startswith(f"a container at byte {offset}: does not inflate")
    assert [d["components"] for d in lines if d["event"] == "diagnosis"][-1] == ["drive"]
    assert code == 1
    main(["replay", ROBOT, str(path)])
    assert f"skipped 1 unreadable object(s) of {summary['lines']}: object {number}: a container at byte" \
        in capsys.readouterr().out


def test_learn_names_a_blfs_skipped_container(tmp_path, capsys):
    """As replay does: the rest is learned from, the skipped object named."""
    broken = bytearray(container(frames_of(10, 10)))
    broken[40:60] = b"\xff" * 20
    path = tmp_path / "broken.blf"
    blf_file(path, [container(frames_of(10)), bytes(broken), container(frames_of(10, 20))])
    assert main(["model", "learn", str(path), "-o", str(tmp_path / "learned.yaml")]) == 0
    assert "broken.blf: 1 unreadable object skipped (the first: object 2: a container at byte " \
        f"{FILE_HEADER_SIZE + len(container(frames_of(10)))}: does not inflate" in capsys.readouterr().err


def test_a_gzipped_blf_and_one_on_standard_input_read_the_same(tmp_path):
    """Neither can seek: the reader only reads on (and puts back what a
    search read too far)."""
    path = tmp_path / "variety.blf"
    write_blf(path, variety(500), max_container_size=1000)
    expected = [fields(f) for f in theirs(path)]
    packed = tmp_path / "variety.blf.gz"
    packed.write_bytes(gzip.compress(path.read_bytes()))
    log = read_log(str(packed))
    assert [fields(f) for f in log] == expected and log.error is None and log.skipped == 0
    proc = subprocess.run([sys.executable, "-m", "candiag", "replay", ROBOT, "-", "--format", "blf", "--json"],
                          input=path.read_bytes(), capture_output=True, timeout=60)
    summary = json.loads(proc.stdout.decode().splitlines()[-1])
    assert summary["frames"] == len(expected) and summary["read_error"] is None, proc.stderr
