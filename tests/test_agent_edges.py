"""The agent's edges: the durable event log, the owner-only control socket,
sd_notify."""

from __future__ import annotations

import json
import os
import socket
import stat

import pytest

from candiag.agent.control import ControlServer, query
from candiag.agent.eventlog import EventLog, read_events, repair_history
from candiag.agent.sdnotify import SdNotify
from candiag.errors import CandiagError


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
