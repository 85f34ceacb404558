"""The agent's edges: the durable event log, the owner-only control socket,
sd_notify."""

from __future__ import annotations

import json
import os
import re
import socket
import stat
import subprocess
import sys
import threading
import time

import pytest

from candiag.agent.control import ControlServer, query
from candiag.agent.eventlog import EventLog, read_events, repair_history
from candiag.agent.sdnotify import SdNotify
from candiag.errors import CandiagError

from . import fullfs_helper

_NO_FULLFS = fullfs_helper.unavailable()
needs_fullfs = pytest.mark.skipif(_NO_FULLFS is not None, reason=_NO_FULLFS or "")


def test_event_log_is_append_only_and_survives_a_torn_line(tmp_path, caplog):
    path = tmp_path / "events.jsonl"
    log = EventLog(path, wall=lambda: 1000.0, clock=lambda: 5.0)
    log.append("violated", {"observer": "motion_delta"})
    log.append("plan", {"restart": ["BehaviorEngine", "Motion"]})
    log.close()
    with open(path, "ab") as f:
        f.write(b'{"event": "repa')  # killed mid-write
    again = EventLog(path, wall=lambda: 1001.0, clock=lambda: 1.0)
    again.append("started", {})
    again.close()
    events = list(read_events(path))
    assert [e["event"] for e in events] == ["violated", "plan", "started"]  # only the torn line is lost
    assert events[0] == {"wall": 1000.0, "t": 5.0, "event": "violated", "observer": "motion_delta"}
    assert [r.getMessage() for r in caplog.records if r.name == "candiag.agent.eventlog"] == [
        f"event log: unreadable lines skipped: path={path} lines=1 first=3"]


def test_a_torn_last_line_is_skipped_when_read_back(tmp_path):
    path = tmp_path / "events.jsonl"
    log = EventLog(path, wall=iter([100.0, 150.0]).__next__, clock=lambda: 0.0)
    log.append("plan", {"restart": ["WorldModel"]})
    log.append("plan", {"restart": ["Motion"]})
    log.close()
    path.write_bytes(path.read_bytes()[:-7])  # the last line cut, no newline
    assert [e["restart"] for e in read_events(path)] == [["WorldModel"]]
    assert repair_history(path, now_wall=200.0, now_mono=10.0) == {"WorldModel": [-90.0]}


# the event log on a real, tiny file system filled to the last byte: the
# scenario runs inside the helper's mount namespace and prints what it saw
FULL_DISK_PY = """\
import json, os, sys
from candiag.agent.eventlog import EventLog
d = sys.argv[1]
path = os.path.join(d, "events.jsonl")
now = [0.0]
log = EventLog(path, wall=lambda: 1000.0 + now[0], clock=lambda: now[0], ring_size=50)
log.append("started", {})
with open(os.path.join(d, "fill"), "ab", buffering=0) as f:  # the disk full but for the log's own page
    try:
        while True:
            f.write(b"x" * 4096)
            f.flush()
    except OSError:
        pass
out = {}
n = 0
while log.error is None:  # until the log's page is full: one write stops short there
    n += 1
    log.append("violated", {"observer": "o%d" % n, "detail": "y" * 300})
out["written_before"] = n - 1
out["error"] = log.error
out["whole_while_full"] = open(path, "rb").read().endswith(b"\\n")
for k in range(80):
    n += 1
    log.append("violated", {"observer": "o%d" % n, "detail": "y" * 300})
out["status_full"] = log.status()
out["count"] = log.count
os.remove(os.path.join(d, "fill"))
out["retry_too_soon"] = log.retry()
now[0] += 1.0
out["retry"] = log.retry()
out["status_after"] = log.status()
log.append("ok", {"observer": "o1"})
log.close()
out["lines"] = open(path, "rb").read().decode().split("\\n")
print(json.dumps(out))
"""


@needs_fullfs
def test_a_full_disk_keeps_the_events_in_a_ring_and_writes_only_whole_lines(tmp_path):
    mnt = tmp_path / "fs"
    mnt.mkdir()
    proc = subprocess.run(fullfs_helper.wrap(mnt, "64k", [sys.executable, "-c", FULL_DISK_PY,
                                                          str(mnt)]),
                          cwd=fullfs_helper.ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    # the write that reaches the end of the space stops short (cut off again); or, when a
    # line fitted exactly, the next one gets ENOSPC
    assert out["error"] == "No space left on device" or \
        re.fullmatch(r"short write: \d+ of \d+ bytes", out["error"]), out["error"]
    assert out["whole_while_full"] is True
    assert out["written_before"] >= 1
    failed = 1 + 80  # the append that failed first, then 80 more
    assert out["status_full"] == {"ok": False, "error": out["error"],
                                  "pending": 50, "dropped": failed - 50}
    assert out["count"] == 1 + out["written_before"] + failed
    assert out["retry_too_soon"] is False  # retries wait retry_s (the fake clock)
    assert out["retry"] is True
    assert out["status_after"] == {"ok": True, "error": None, "pending": 0, "dropped": 0}
    assert "event log failed: path=" in proc.stderr and f"error={out['error']}" in proc.stderr
    assert "event log recovered: path=" in proc.stderr and "written=50 dropped=31" in proc.stderr
    *lines, last = out["lines"]
    assert last == ""  # the file ends with a newline
    records = [json.loads(line) for line in lines]  # every line whole
    observers = [r.get("observer") for r in records if r["event"] == "violated"]
    kept = [f"o{k}" for k in range(1, out["written_before"] + 1)] + \
        [f"o{k}" for k in range(out["written_before"] + failed - 49, out["written_before"] + failed + 1)]
    assert observers == kept  # the first ones, then the ring's in order: none twice
    assert [r["event"] for r in records][-2:] == ["event log recovered", "ok"]
    assert records[-2]["written"] == 50 and records[-2]["dropped"] == failed - 50
    assert records[-2]["failed_wall"] == 1000.0


def test_a_log_that_cannot_even_be_opened_keeps_its_records_until_it_can(tmp_path):
    blocker = tmp_path / "run"
    blocker.write_text("a file where the log's folder should be")
    now = [0.0]
    log = EventLog(blocker / "events.jsonl", wall=lambda: 1000.0 + now[0], clock=lambda: now[0])
    assert log.status()["ok"] is False and log.status()["error"] in ("File exists", "Not a directory")
    log.append("started", {})
    log.append("violated", {"observer": "motion_delta"})
    assert log.status()["pending"] == 2 and log.count == 2
    blocker.unlink()
    assert log.retry() is False  # not before retry_s (the fake clock)
    now[0] = 1.0
    assert log.retry() is True
    log.close()
    assert [e["event"] for e in read_events(blocker / "events.jsonl")] == \
        ["started", "violated", "event log recovered"]


def test_repair_history_for_the_rate_limit(tmp_path):
    path = tmp_path / "events.jsonl"
    log = EventLog(path, wall=iter([100.0, 150.0, 160.0]).__next__, clock=lambda: 0.0)
    log.append("plan", {"restart": ["WorldModel"]})
    log.append("plan", {"restart": ["WorldModel", "X"], "dry_run": True})
    log.append("plan", {"restart": ["Motion"]})
    log.close()
    history = repair_history(path, now_wall=200.0, now_mono=10.0)
    assert history == {"WorldModel": [10.0 - 100.0], "Motion": [10.0 - 40.0]}


def test_control_socket_is_owner_only_and_answers(tmp_path):
    path = tmp_path / "run" / "candiag.sock"
    server = ControlServer(path, lambda req: {"echo": req.get("cmd")})
    server.start()
    try:
        mode = stat.S_IMODE(os.stat(path).st_mode)
        assert mode == 0o600
        assert query(path, {"cmd": "status"}) == {"echo": "status"}
        with pytest.raises(CandiagError):
            ControlServer(path, lambda req: {}).start()  # a second agent on the same socket
    finally:
        server.stop()
    assert not path.exists()
    with pytest.raises(CandiagError) as info:
        query(path, {"cmd": "status"})
    assert str(info.value).startswith(f"no agent answers on {path}")


def test_control_socket_survives_a_bad_client(tmp_path):
    path = tmp_path / "c.sock"
    server = ControlServer(path, lambda req: {"ok": True})
    server.start()
    try:
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.connect(str(path))
        s.sendall(b"not json\n")
        assert json.loads(s.recv(1000)) ["error"]
        s.close()
        assert query(path, {"cmd": "status"}) == {"ok": True}
    finally:
        server.stop()


def _wakeups(thread: threading.Thread) -> int:
    """How often ``thread`` gave up the CPU to wait (its voluntary context
    switches, /proc): a thread asleep until it is woken does not add any."""
    with open(f"/proc/self/task/{thread.native_id}/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("voluntary_ctxt_switches"))


@pytest.mark.skipif(not os.path.isdir("/proc/self/task"), reason="needs Linux /proc")
def test_control_server_sleeps_until_a_client_or_stop(tmp_path):
    # it used to wake every 0.2 s to look for stop(): 5 wake-ups a second
    # of an idle agent, for nothing
    path = tmp_path / "c.sock"
    server = ControlServer(path, lambda req: {"ok": True})
    server.start()
    try:
        assert query(path, {"cmd": "status"}) == {"ok": True}
        thread = server._thread
        assert thread is not None
        before, deadline = -1, time.monotonic() + 5
        while _wakeups(thread) != before and time.monotonic() < deadline:  # back in its wait
            before = _wakeups(thread)
            time.sleep(0.05)
        time.sleep(0.5)
        assert _wakeups(thread) == before
        assert query(path, {"cmd": "status"}) == {"ok": True}
        # (the answer may be read before the server is back in its wait, which
        # is where the count goes up)
        deadline = time.monotonic() + 5
        while _wakeups(thread) == before and time.monotonic() < deadline:
            time.sleep(0.01)
        assert _wakeups(thread) > before
    finally:
        server.stop()
    assert not thread.is_alive()  # stop() ended the wait at once


def test_sd_notify_sends_ready_and_watchdog(tmp_path):
    addr = str(tmp_path / "notify")
    sink = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sink.bind(addr)
    try:
        notify = SdNotify({"NOTIFY_SOCKET": addr, "WATCHDOG_USEC": "4000000"})
        assert notify.enabled and notify.watchdog_s == 4.0
        assert notify.ready("watching") and notify.watchdog()
        assert sink.recv(100) == b"READY=1\nSTATUS=watching"
        assert sink.recv(100) == b"WATCHDOG=1"
    finally:
        sink.close()
    off = SdNotify({})
    assert not off.enabled and off.ready() is False and off.sent == []


# -- safe-state commands: real processes ------------------------------------------
def _safe_state(tmp_path, timeout_s=30.0):
    from candiag.agent.safestate import SafeState

    events: list[tuple[str, dict]] = []
    runner = SafeState(lambda verb, fields: events.append((verb, fields)), tmp_path / "logs")
    runner.timeout_s = timeout_s
    return runner, events


def test_a_safe_state_command_runs_beside_the_loop_and_is_killed_after_its_timeout(tmp_path):
    runner, events = _safe_state(tmp_path, timeout_s=1.0)
    marker = tmp_path / "ran"
    runner.run("Motion", [sys.executable, "-c",
                          f"import pathlib, time; pathlib.Path({str(marker)!r}).touch(); "
                          "time.sleep(60)"])
    # run() came back while the command runs: it does not hold the agent's loop
    entry = runner.status()["Motion"]
    assert entry["state"] == "running" and events == []
    assert runner.join(20) == []
    assert events == [("safe state failed", {"component": "Motion", "argv": events[0][1]["argv"],
                                             "error": "still running after 1 s: killed"})]
    assert marker.exists()
    status = runner.status()["Motion"]
    assert status["state"] == "failed" and status["error"] == "still running after 1 s: killed"
    with pytest.raises(ProcessLookupError):
        os.kill(status["pid"], 0)  # killed and reaped


@pytest.mark.parametrize("argv, error", [
    (["/nonexistent/stop-motors", "--now"], "No such file or directory: /nonexistent/stop-motors"),
    ([], "empty command"),
    (["stop\0motors"], "embedded null byte"),
    ([sys.executable, "-c", "raise SystemExit(3)"], "exit status 3"),
    ([sys.executable, "-c", "import os, signal; os.kill(os.getpid(), signal.SIGTERM)"],
     "killed by SIGTERM"),
])
def test_a_failing_safe_state_command_is_reported_never_raised(tmp_path, argv, error):
    runner, events = _safe_state(tmp_path)
    runner.run("Motion", argv)
    assert runner.join(20) == []
    ((verb, fields),) = events
    assert (verb, fields["component"], fields["error"]) == ("safe state failed", "Motion", error)
    assert runner.status()["Motion"]["state"] == "failed"


def test_a_safe_state_command_that_works_is_reported_with_its_output_logged(tmp_path):
    runner, events = _safe_state(tmp_path)
    runner.run("Motion", [sys.executable, "-c", "print('motors stopped')"])
    assert runner.join(20) == []
    assert events == [("safe state", {"component": "Motion", "argv": events[0][1]["argv"],
                                      "exit": 0})]
    assert runner.status()["Motion"]["state"] == "done"
    assert (tmp_path / "logs" / "Motion.safe-state.log").read_text() == "motors stopped\n"
