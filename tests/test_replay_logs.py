"""candiag replay on logs that are not clean: error frames, the end of the
recording, unreadable lines, bad timestamps, exit statuses and memory,
each written in python-can's formats with its writers (as text where no
writer makes the form)."""

from __future__ import annotations

import gzip
import json
import math
import os
import struct
import subprocess
import sys

import can
import pytest

from candiag.cli import main

from .test_replay import ROBOT, robot_bus, write_log

T0 = 1_700_000_000.0  # BLF keeps wall-clock times in its header: use one
ERROR_PASSIVE = (0x004, bytes([0, 0x20, 0, 0, 0, 0, 0, 0]))  # CAN_ERR_CRTL, TX passive
BUS_OFF = (0x040, bytes(8))


def run(capsys, *args):
    code = main(["replay", ROBOT, *map(str, args), "--json"])
    captured = capsys.readouterr()
    run.err = captured.err
    return code, [json.loads(line) for line in captured.out.splitlines()]


def diagnoses(lines):
    return [line["components"] for line in lines if line["event"] == "diagnosis"]


def summary(lines):
    assert lines[-1]["event"] == "summary"
    return lines[-1]


def error_frame(t, cls_data):
    cls, data = cls_data
    return can.Message(timestamp=t, arbitration_id=cls, data=data, is_error_frame=True,
                       is_extended_id=True)


def candump_line(t, can_id, data):
    return f"({t:.6f}) can0 {can_id:08X}#{data.hex().upper()}"


def write_with_errors(path, frames, errors):
    """Frames and SocketCAN error frames ((t, (class, data))) in time order,
    each format as it can carry an error frame's class: python-can's .log
    writer drops it (written as candump text here), .asc has no field for
    it (a frame line with the flagged id, through the writer's log_event),
    .trc writes no error frames (a frame with the flagged id)."""
    merged = sorted([(m.timestamp, 0, m) for m in frames] + [(t, 1, cd) for t, cd in errors],
                    key=lambda x: (x[0], x[1]))
    suffix = path.suffix
    if suffix == ".log":
        plain = path.with_suffix(".tmp.log")
        lines = []
        for t, is_error, item in merged:
            if is_error:
                lines.append(candump_line(t, 0x20000000 | item[0], item[1]))
            else:
                write_log(plain, [item])
                lines.append(plain.read_text().strip())
        path.write_text("\n".join(lines) + "\n")
        plain.unlink()
        return
    if suffix == ".asc":
        writer = can.ASCWriter(str(path))
        for t, is_error, item in merged:
            if is_error:
                cls, data = item
                writer.log_event(f"1  {0x20000000 | cls:X}x{'':<6} Rx   d {len(data)} {data.hex(' ').upper()}", t)
            else:
                writer.on_message_received(item)
        writer.stop()
        return
    with can.Logger(str(path)) as logger:
        for t, is_error, item in merged:
            if not is_error:
                logger.on_message_received(item)
            elif suffix == ".trc":
                cls, data = item
                logger.on_message_received(can.Message(timestamp=t, arbitration_id=0x20000000 | cls,
                                                       data=data, is_extended_id=True))
            else:
                logger.on_message_received(error_frame(t, item))


# -- error frames ------------------------------------------------------------------
def test_a_bus_off_error_frame_in_a_candump_log_is_read_with_its_class(tmp_path, capsys):
    log = tmp_path / "busoff.log"
    write_with_errors(log, robot_bus(t0=T0, seconds=2.0), [(T0 + 2.0, BUS_OFF)])
    assert "20000040#0000000000000000" in log.read_text()
    code, lines = run(capsys, log, "--end", 4.0)
    violated = [line for line in lines if line["event"] == "violated" and line["observer"] == "can0_state"]
    assert violated and violated[0]["detail"] == "bus-off" and violated[0]["t"] == pytest.approx(2.0)
    assert code == 1
    bus = summary(lines)["bus"]
    assert bus["error_frames"] == 1 and bus["error_frames_by_class"] == {"bus_off": 1}


@pytest.mark.parametrize("name", ["bus.log", "bus.asc", "bus.blf", "bus.csv", "bus.trc"])
def test_error_frames_keep_class_and_data_in_every_format(tmp_path, capsys, name):
    """Error-passive (class CAN_ERR_CRTL, data[1] TX passive) every 100 ms
    from 1 s on while frames go on: seen only with class and data."""
    path = tmp_path / name
    errors = [(T0 + 1.0 + 0.1 * i + 0.0005, ERROR_PASSIVE) for i in range(20)]
    write_with_errors(path, robot_bus(t0=T0, seconds=4.0), errors)
    code, lines = run(capsys, path)
    passive = [line for line in lines if line["event"] == "violated" and line["observer"] == "can0_state"]
    assert passive and passive[0]["detail"] == "error-passive", (name, passive)
    assert passive[0]["t"] == pytest.approx(1.0, abs=0.011)
    assert code == 1
    bus = summary(lines)["bus"]
    assert bus["error_frames"] == 20 and bus["error_frames_by_class"] == {"controller": 20}, name


# -- the end of the recording ---------------------------------------------------------
def dead_after_2s():
    return robot_bus(t0=T0, seconds=2.0)


def test_a_blf_header_and_an_asc_last_line_give_the_end_after_a_dead_bus(tmp_path, capsys):
    """The bus dies at 2 s, the recording goes on to 7 s: the BLF header's
    stop time, the .asc's last event line."""
    blf, asc = tmp_path / "dead.blf", tmp_path / "dead.asc"
    for path, writer_type in ((blf, can.BLFWriter), (asc, can.ASCWriter)):
        writer = writer_type(str(path))
        for msg in dead_after_2s():
            writer.on_message_received(msg)
        writer.log_event("Stop of measurement", T0 + 7.0)
        writer.stop()
    for path, source in ((blf, "the BLF header"), (asc, "the last line of the .asc")):
        code, lines = run(capsys, path)
        assert code == 1, path
        assert diagnoses(lines)[-1] == ["can0"], path  # every frame silent: the bus
        s = summary(lines)
        assert s["end_from"] == source and s["judged_to_s"] == pytest.approx(7.0, abs=0.002)
        assert s["last_frame_s"] == pytest.approx(1.983, abs=0.001)


@pytest.mark.parametrize("name", ["dead.log", "dead.csv", "dead.trc"])
def test_end_seconds_judges_the_silence_of_formats_without_an_end(tmp_path, capsys, name):
    path = tmp_path / name
    write_log(path, dead_after_2s())
    code, lines = run(capsys, path)
    assert code == 0 and diagnoses(lines) == []
    s = summary(lines)
    assert s["end_from"] is None and s["judged_to_s"] == s["last_frame_s"]
    assert {"sync", "drive_heartbeat", "sonar_heartbeat"} <= set(s["waiting"])
    main(["replay", ROBOT, str(path)])
    out = capsys.readouterr().out
    assert "the silence after it was not judged" in out
    assert "still waiting when the log ended: can0_state, drive_heartbeat" in out
    code, lines = run(capsys, path, "--end", 7.0)
    assert code == 1 and diagnoses(lines)[-1] == ["can0"]
    assert summary(lines)["end_from"] == "--end" and summary(lines)["judged_to_s"] == 7.0


def test_a_bad_end_is_a_usage_error(tmp_path, capsys):
    path = tmp_path / "ok.log"
    write_log(path, robot_bus(t0=T0, seconds=1.0))
    assert main(["replay", ROBOT, str(path), "--end", "nan"]) == 2
    assert "--end nan: expected seconds >= 0" in capsys.readouterr().err


# -- lines that cannot be read ------------------------------------------------------
BAD_LOG_LINES = [
    "(1700000001.000000) can0 123#00 T extra",       # too many values
    "(1700000001.000100) can0 123###1122",          # CAN XL
    "(1700000001.000200) can0 12#00",               # a 2-digit id
    "1700000001.000300 can0 123#00",                # no parentheses
    "(1700000001.000400) can0 123#0011223344556677889900",  # 11 bytes on CAN
    "(1700000001.000500) can0 123##4" + "00" * 9,    # 9 bytes: no CAN FD length
    "\x00" * 40,
]


def test_bad_candump_lines_are_skipped_counted_and_the_rest_judged(tmp_path, capsys):
    path = tmp_path / "bad.log"
    write_log(path, robot_bus(t0=T0, seconds=4.0, drive_until=2.5))
    lines = path.read_text().splitlines()
    good_forms = ["(1700000001.000600) can0 123##3112233445566778899001122",  # CAN FD, BRS+ESI
                  "(1700000001.000700) can0 123#1122334455667788_F",        # DLC 15
                  "(1700000001.000800) can0 123#R5"]
    overlong = "(1700000001.000900) can0 123#" + "0" * 100_000
    text = "\n".join(lines[:300] + BAD_LOG_LINES + good_forms + [overlong] + lines[300:]) + "\n"
    path.write_text(text)
    code, out = run(capsys, path)
    assert code == 1 and diagnoses(out)[-1] == ["drive"]  # the fault at 2.5 s, after the bad lines
    s = summary(out)
    assert s["skipped_lines"] == len(BAD_LOG_LINES) + 1
    assert s["lines"] == len(lines) + len(BAD_LOG_LINES) + len(good_forms) + 1
    assert [b["line"] for b in s["bad_lines"]] == [301, 302, 303, 304, 305]
    reasons = [b["reason"] for b in s["bad_lines"]]
    assert reasons == ["expected '(SECONDS) CHANNEL ID#DATA'", "a CAN XL frame (not read)",
                       "expected a CAN id of 3 or 8 hex digits, got '12'",
                       "expected a timestamp in parentheses, got '1700000001.000300'",
                       "more than 8 data bytes: '0011223344556677889900'..."]
    assert s["bus"]["frames"] == len(lines) + len(good_forms)  # the FD, DLC-15 and remote forms read
    main(["replay", ROBOT, str(path)])
    assert f"skipped {len(BAD_LOG_LINES) + 1} unreadable line(s) of {s['lines']}: line 301: " \
        in capsys.readouterr().out


def test_bad_asc_lines_are_skipped_and_counted(tmp_path, capsys):
    path = tmp_path / "bad.asc"
    write_log(path, robot_bus(t0=T0, seconds=4.0, sonar_until=2.5))
    lines = path.read_text().splitlines()
    bad = ["   1.000000 1  1G3             Rx   d 8 00 00 00 00 00 00 00 00",  # not a hex id
           "   1.000100 1  123             Rx   d",                             # no DLC
           "garbage in the middle"]
    path.write_text("\n".join(lines[:300] + bad + lines[300:]) + "\n")
    code, out = run(capsys, path)
    assert code == 1 and diagnoses(out)[-1] == ["sonar"]
    s = summary(out)
    assert s["skipped_lines"] == 3 and [b["line"] for b in s["bad_lines"]] == [301, 302, 303]
    assert s["bad_lines"][2]["reason"] == "not an ASC line"


def test_bad_csv_lines_are_skipped_and_a_broken_trc_stops_there_and_says_where(tmp_path, capsys):
    csv = tmp_path / "bad.csv"
    write_log(csv, robot_bus(t0=T0, seconds=4.0, drive_until=2.5))
    lines = csv.read_text().splitlines()
    csv.write_text("\n".join(lines[:200] + ["1,2,3", "x" * 10_000] + lines[200:]) + "\n")
    code, out = run(capsys, csv)
    assert code == 1 and diagnoses(out)[-1] == ["drive"]  # the fault after the bad lines
    s = summary(out)
    assert s["skipped_lines"] == 2 and s["read_error"] is None
    assert [(b["line"], b["reason"][:40]) for b in s["bad_lines"]] == \
        [(201, "ValueError: not enough values to unpack "), (202, "ValueError: longer than 4096 characters")]
    assert s["bus"]["frames"] == len(lines) - 1  # all but the header

    trc = tmp_path / "bad.trc"
    write_log(trc, robot_bus(t0=T0, seconds=2.0))
    lines = trc.read_text().splitlines()
    bad = "     99       1.000 DT  1     0XYZ Rx -  8    00 00 00 00 00 00 00 00"
    trc.write_text("\n".join(lines[:200] + [bad] + lines[200:]) + "\n")
    code, out = run(capsys, trc)
    assert "bad.trc: broken at line 201: " in run.err
    assert code == 2 and diagnoses(out) == []  # healthy up to there, but not all was read
    assert summary(out)["read_error"].startswith(f"{trc}: broken at line 201")


# -- timestamps -------------------------------------------------------------------------
def candump_log(path, frames, edit):
    write_log(path, frames)
    lines = path.read_text().splitlines()
    path.write_text("\n".join(edit(lines)) + "\n")


def set_stamp(line, stamp):
    return f"({stamp}) " + line.split(") ", 1)[1]


@pytest.mark.parametrize("stamp", ["nan", "inf", "1e300", "-1e300"])
def test_a_timestamp_that_is_no_time_hides_no_lost_heartbeat(tmp_path, capsys, stamp):
    path = tmp_path / "nan.log"
    frames = robot_bus(t0=T0, seconds=4.0, drive_until=2.0)

    def edit(lines):
        lines[100] = set_stamp(lines[100], stamp)   # before the fault
        lines[-50] = set_stamp(lines[-50], stamp)   # after it
        return lines

    candump_log(path, frames, edit)
    code, out = run(capsys, path)
    assert code == 1 and diagnoses(out)[-1] == ["drive"]
    t = summary(out)["timestamps"]
    assert t["not_a_time"] == 2 and [i["line"] for i in t["first"]] == [101, len(frames) - 49]
    assert t["first"][0]["detail"] == f"timestamp {float(stamp)!r}"
    assert summary(out)["judged_to_s"] < 4.0  # the time did not run off to 1e300


def test_a_timestamp_that_is_no_time_in_a_healthy_log_exits_2(tmp_path, capsys):
    path = tmp_path / "nan.csv"
    frames = robot_bus(t0=T0, seconds=2.0)
    frames[100].timestamp = math.nan
    write_log(path, frames)
    code, out = run(capsys, path)
    assert code == 2 and diagnoses(out) == []
    assert summary(out)["timestamps"]["first"] == [{"frame": 101, "kind": "not_a_time",
                                                    "detail": "timestamp nan"}]


def test_steps_back_and_spikes_are_judged_by_arrival_without_gaps_of_0_ms(tmp_path, capsys):
    """A frame 5 s back, a frame 1e5 s ahead, then the whole rest of the log
    on a clock reset 100 s back: no babbling, no dead bus, no false fault."""
    path = tmp_path / "jumps.log"
    frames = robot_bus(t0=T0, seconds=4.0)

    def edit(lines):
        lines[200] = set_stamp(lines[200], f"{T0 - 5:.6f}")
        lines[300] = set_stamp(lines[300], f"{T0 + 1e5:.6f}")
        for i in range(400, len(lines)):
            stamp = float(lines[i][1:].split(")")[0])
            lines[i] = set_stamp(lines[i], f"{stamp - 100:.6f}")
        return lines

    candump_log(path, frames, edit)
    code, out = run(capsys, path)
    assert [line for line in out if line["event"] == "violated"] == []
    assert code == 0
    s = summary(out)
    t = s["timestamps"]
    assert (t["back"], t["ahead"], t["not_a_time"]) == (2, 1, 0)
    assert [(i["line"], i["kind"]) for i in t["first"]] == [(201, "back"), (301, "ahead"), (401, "back")]
    assert s["judged_to_s"] == pytest.approx(3.983, abs=0.01)  # the reset followed, no time lost
    sync = next(i for i in s["bus"]["ids"] if i["id"] == "0x080")
    assert sync["gap_min_ms"] > 5  # no 0 ms gap measured across a jump


# -- exit statuses and the text ------------------------------------------------------------
def test_a_fault_that_recovered_still_exits_1(tmp_path, capsys):
    frames = [m for m in robot_bus(t0=T0, seconds=5.0)
              if not (m.arbitration_id in (0x182, 0x702) and T0 + 1.0 <= m.timestamp < T0 + 2.5)]
    path = tmp_path / "recovered.blf"
    write_log(path, frames)
    code, out = run(capsys, path)
    assert diagnoses(out)[0] == ["drive"] and diagnoses(out)[-1] == []  # found, then all well
    assert code == 1


def test_a_fault_in_the_last_moment_says_it_had_not_settled(tmp_path, capsys):
    path = tmp_path / "late.log"
    write_log(path, robot_bus(t0=T0, seconds=3.0, drive_until=2.5))
    assert main(["replay", ROBOT, str(path)]) == 1
    out = capsys.readouterr().out
    assert "AB(drive)" in out and "not settled: the log ended first" in out


def test_an_empty_log_and_a_missing_one_exit_2(tmp_path, capsys):
    empty = tmp_path / "empty.log"
    empty.write_text("")
    assert main(["replay", ROBOT, str(empty)]) == 2
    assert main(["replay", ROBOT, str(tmp_path / "missing.log")]) == 2
    assert "missing.log: cannot read: No such file or directory" in capsys.readouterr().err
    assert main(["replay", ROBOT, str(empty), "--bus", "drive"]) == 2
    assert "error: unknown bus drive (the model's: can0)" in capsys.readouterr().err
    odd = tmp_path / "bus.txt"
    odd.write_text("x\n")
    assert main(["replay", ROBOT, str(odd)]) == 2
    assert "a log named .txt: expected one of asc, blf, csv, db, log, mf4, trc" in capsys.readouterr().err


# -- memory and what is not a file ------------------------------------------------------------
def replay_rss(*args, stdin=None, timeout=60):
    """Exit code, output and peak RSS (MB) of candiag replay in a process of its own."""
    code = ("import resource, sys\nfrom candiag.cli import main\n"
            "rc = main(sys.argv[1:])\n"
            "print('RSS', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss // 1024, file=sys.stderr)\n"
            "sys.exit(rc)\n")
    proc = subprocess.run([sys.executable, "-c", code, "replay", ROBOT, *map(str, args)],
                          input=stdin, capture_output=True, timeout=timeout)
    rss = int(proc.stderr.decode().rsplit("RSS ", 1)[1])
    return proc.returncode, proc.stdout.decode(), proc.stderr.decode(), rss


def test_a_device_and_a_fifo_are_refused_at_once(tmp_path):
    fifo = tmp_path / "bus.log"
    os.mkfifo(fifo)
    for path in ("/dev/zero", fifo, tmp_path):
        code, _, err, _ = replay_rss(path, timeout=20)
        assert code == 2 and "not a regular file" in err, path


def test_standard_input_is_read_when_asked_for(tmp_path):
    path = tmp_path / "drive.log"
    write_log(path, robot_bus(t0=T0, seconds=3.0, drive_until=1.5))
    code, out, _, _ = replay_rss("-", stdin=path.read_bytes())
    assert code == 1 and "AB(drive)" in out
    gz = gzip.compress(path.read_bytes())
    code, out, _, _ = replay_rss("-", "--format", "log.gz", stdin=gz)
    assert code == 1 and "AB(drive)" in out


def test_memory_stays_flat_on_huge_lines_headers_and_long_logs(tmp_path):
    nolines = tmp_path / "zeros.log.gz"
    with gzip.open(nolines, "wb", compresslevel=1) as f:
        for _ in range(64):
            f.write(b"\x00" * (1 << 20))  # 64 MB, no newline
    code, out, _, rss_gz = replay_rss(nolines)
    assert code == 2 and "skipped 1 unreadable line(s) of 1" in out

    blf = tmp_path / "huge.blf"
    write_log(blf, robot_bus(t0=T0, seconds=1.0))
    data = bytearray(blf.read_bytes())
    struct.pack_into("<L", data, 4, 1 << 30)  # the file header declares 1 GB
    blf.write_bytes(bytes(data))
    code, _, err, rss_blf = replay_rss(blf)
    assert code == 2 and "an object of 1073741752 bytes at byte 72" in err

    short, long = tmp_path / "short.log", tmp_path / "long.log"
    write_log(short, robot_bus(t0=T0, seconds=2.0))
    frames = robot_bus(t0=T0, seconds=2.0)
    with open(long, "w") as f:  # 800 s, 136,000 frames, as text (the writer is slow)
        for k in range(400):
            for m in frames:
                f.write(f"({m.timestamp + 2.0 * k:.6f}) can0 {m.arbitration_id:03X}#{m.data.hex()}\n")
    code_short, _, _, rss_short = replay_rss(short)
    code_long, out, _, rss_long = replay_rss(long)
    assert code_short == code_long == 0
    assert "136000 frames over 799.983 s" in out
    assert rss_long - rss_short < 8, (rss_short, rss_long)
    assert max(rss_gz, rss_blf) - rss_short < 16, (rss_short, rss_gz, rss_blf)


def test_ever_new_ids_do_not_grow_the_statistics(tmp_path, capsys):
    from candiag.observers.frames import MAX_IDS

    path = tmp_path / "ids.log"
    with open(path, "w") as f:
        for i in range(MAX_IDS + 1000):
            f.write(f"({T0 + i * 1e-4:.6f}) can0 {0x100000 + i:08X}#00\n")
    code, out = run(capsys, path)
    bus = summary(out)["bus"]
    assert len(bus["ids"]) == MAX_IDS and bus["frames"] == MAX_IDS + 1000


def test_the_engine_takes_a_frame_without_a_number_for_a_time(robot):
    from candiag.replay import ReplayEngine

    engine = ReplayEngine(robot)
    frames = robot_bus(t0=T0, seconds=1.0)
    frames[10].timestamp = None
    frames[0].timestamp = "garbage"
    for msg in frames:
        engine.feed(msg)
    engine.finish()
    assert engine.frames == len(frames) and engine.timestamps.counts["not_a_time"] == 2
    assert [i["frame"] for i in engine.timestamps.first] == [1, 11]


def test_a_flood_of_error_frames_at_one_instant_is_bounded(robot):
    from candiag.observers.busstate import MAX_ERRORS
    from candiag.replay import ReplayEngine

    engine = ReplayEngine(robot)
    for i in range(MAX_ERRORS + 5000):  # every time unreadable: all judged at 0
        engine.feed(error_frame(math.nan, ERROR_PASSIVE))
    engine.finish()
    state = engine.monitor.logics["can0_state"]
    assert len(state.errors) == MAX_ERRORS and state.error_frames == MAX_ERRORS + 5000
    assert state.state.value == "violated"


def test_events_go_out_as_found_in_the_order_of_the_timeline(tmp_path, robot):
    """A sink gets what the timeline holds, in the same order, on a log
    with a fault, a recovery, jumps and a flood of EMCYs."""
    from candiag.replay import replay

    frames = [m for m in robot_bus(t0=T0, seconds=6.0)
              if not (m.arbitration_id in (0x182, 0x702) and T0 + 1.0 <= m.timestamp < T0 + 2.5)]
    frames += [can.Message(timestamp=T0 + 3.0 + i * 0.005, arbitration_id=0x082, is_extended_id=False,
                           data=bytes([0x10 if i % 2 else 0, 0x10, 1, 0, 0, 0, 0, 0])) for i in range(200)]
    frames.sort(key=lambda m: m.timestamp)
    frames[500].timestamp -= 3.0
    frames[700].timestamp = math.nan
    kept, _, _ = replay(robot, frames, end=9.0)
    got = []
    assert replay(robot, frames, end=9.0, sink=got.append)[0] == []
    assert [e.to_json() for e in got] == [e.to_json() for e in kept]
    assert len(got) > 200 and {"notice", "diagnosis", "violated", "ok"} <= {e.event for e in got}


def test_memory_stays_flat_in_the_number_of_events(tmp_path):
    """An EMCY every 5 ms, raised and reset: a notice and two changes each."""
    logs = {}
    for n in (10_000, 100_000):
        path = logs[n] = tmp_path / f"emcy{n}.log"
        with open(path, "w") as f:
            for i in range(n):
                code = "0010" if i % 2 else "0000"
                f.write(f"({T0 + i * 0.005:.6f}) can0 082#{code}010000000000\n")
    code, out_small, _, rss_small = replay_rss(logs[10_000], "--json")
    code, out_big, _, rss_big = replay_rss(logs[100_000], "--json")
    assert out_big.count('"event": "notice"') == 50_000
    assert rss_big - rss_small < 8, (rss_small, rss_big)


# -- a bus is not only dead or alive; a node that resets itself ----------------------------
FORMATS = ["bus.log", "bus.asc", "bus.blf", "bus.csv", "bus.trc"]
NO_ACK = (0x020, bytes(8))  # CAN_ERR_ACK: nobody acknowledged a frame (a bad termination)
RESTARTED = (0x100, bytes(8))  # CAN_ERR_RESTARTED: the controller is back from bus-off


def notices(lines, observer):
    return [line["detail"] for line in lines if line["event"] == "notice" and line["observer"] == observer]


@pytest.mark.parametrize("name", FORMATS)
def test_error_frames_at_100_per_s_while_every_frame_passes_are_a_degraded_bus(tmp_path, capsys, name):
    path = tmp_path / name
    errors = [(T0 + 1.0 + 0.01 * i + 0.0007, NO_ACK) for i in range(300)]
    write_with_errors(path, robot_bus(t0=T0, seconds=4.0), errors)
    code, lines = run(capsys, path)
    found = [line for line in lines if line["event"] == "diagnosis" and line["components"]]
    assert found and all(d["components"] == ["can0"] for d in found), (name, found)
    assert found[0]["modes"] == {"can0": "degraded"} and "unexplained" not in found[0]
    assert found[0]["repair"] == "report can0 (degraded: not fixed by a restart)"
    assert found[0]["violated"] == ["can0_state"]  # every frame's observer stayed ok
    assert code == 1


@pytest.mark.parametrize("name", FORMATS)
def test_a_bus_off_then_restarted_then_error_active_reads_in_that_order(tmp_path, capsys, name):
    path = tmp_path / name
    frames = robot_bus(t0=T0, seconds=2.0) + robot_bus(t0=T0 + 3.0, seconds=3.0)
    write_with_errors(path, frames, [(T0 + 2.0, BUS_OFF), (T0 + 3.0 - 0.0005, RESTARTED)])
    code, lines = run(capsys, path)
    assert notices(lines, "can0_state") == ["controller bus-off", "controller restarted",
                                            "controller error-active (TEC 0 REC 0)"], name
    state = [(line["event"], line["detail"]) for line in lines if line.get("observer") == "can0_state"
             and line["event"] in ("violated", "ok")]
    assert [e for e, _ in state].count("violated") >= 1
    assert next(s for s in state if s[0] == "violated") == ("violated", "bus-off"), state
    assert state[-1][0] == "ok" and state[-1][1].startswith("error-active, "), state
    # while it was off the bus carried nothing: a dead bus, restarted; not the sonar
    found = [line for line in lines if line["event"] == "diagnosis" and line["components"]]
    assert found and found[0]["components"] == ["can0"] and found[0]["modes"] == {"can0": "dead"}
    assert lines[-2]["event"] == "diagnosis" and lines[-2]["components"] == []  # recovered
    bus = summary(lines)["bus"]
    assert bus["controller"] == "error-active" and bus["tec"] == 0 and bus["rec"] == 0
    assert bus["controller_states"] == ["bus-off", "restarted", "error-active"]
    assert code == 1


@pytest.mark.parametrize("name", FORMATS)
def test_a_log_ending_in_bus_off_is_the_bus_not_a_node(tmp_path, capsys, name):
    path = tmp_path / name
    write_with_errors(path, robot_bus(t0=T0, seconds=2.0), [(T0 + 2.0, BUS_OFF)])
    code, lines = run(capsys, path, "--end", 4.0)
    last = [line for line in lines if line["event"] == "diagnosis"][-1]
    assert last["components"] == ["can0"] and "unexplained" not in last, (name, last)
    assert summary(lines)["bus"]["controller"] == "bus-off"
    assert code == 1


@pytest.mark.parametrize("name", FORMATS)
def test_a_node_that_resets_itself_and_comes_straight_back_is_diagnosed(tmp_path, capsys, name):
    path = tmp_path / name
    frames = robot_bus(t0=T0, seconds=4.0)
    frames.append(can.Message(timestamp=T0 + 2.0005, arbitration_id=0x703, data=b"\x00",
                              is_extended_id=False))  # the sonar's boot-up: a brown-out
    frames.sort(key=lambda m: m.timestamp)
    write_with_errors(path, frames, [])
    code, lines = run(capsys, path)
    assert notices(lines, "sonar_heartbeat")[0].startswith("unexpected boot-up"), name
    violated = [line for line in lines if line["event"] == "violated"]
    assert [v["observer"] for v in violated] == ["sonar_heartbeat"], violated
    assert violated[0]["detail"].startswith("unexpected boot-up") and violated[0]["t"] == pytest.approx(2.0, abs=0.001)
    found = [line for line in lines if line["event"] == "diagnosis" and line["components"]]
    assert found and found[0]["components"] == ["sonar"], found
    assert found[0]["repair"] == "reinit sonar"  # its SDO list applied again
    assert code == 1
