"""System tier: ``candiag status``, ``candiag check`` and ``candiag run``
against real agents, as real subprocesses.

The robot is the demo's (``candiag demo --faults none --keep-running``),
run by tests/netns_helper.py as PID 1 of private network and PID
namespaces: its bus (udp_multicast on loopback) and broker exist only
there, and its agent sees only its own processes. ``status`` and
``inject`` reach it over Unix sockets (they cross network namespaces);
``check`` needs the bus and the broker, so it runs inside the namespaces
(``nsenter``).

The last test runs ``candiag run`` on a small model of its own (one
service that keeps failing), kills the agent with SIGKILL in the middle of
a repair, starts it again, and checks the event log and the rate limit
across both runs.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import psutil
import pytest
import yaml

from tests import netns_helper

ROOT = Path(__file__).resolve().parents[1]
ROBOT_YAML = ROOT / "models" / "robot.yaml"
MULTICAST_GROUP = "239.74.163.2"  # candiag.demo.environment.MULTICAST_GROUP
CLI_TIMEOUT_S = 30
DEMO_UP_TIMEOUT_S = 90
pytestmark = pytest.mark.system

_WHY = netns_helper.unavailable()
needs_netns = pytest.mark.skipif(_WHY is not None, reason=_WHY or "")

SERVICES = ["CAN", "Laser", "Vision", "Motion", "Sonar", "WorldModel", "GoalLocator",
            "BehaviorEngine", "Planner"]


def candiag(*args: str, timeout: float = CLI_TIMEOUT_S,
            prefix: tuple[str, ...] = ()) -> subprocess.CompletedProcess:
    return subprocess.run([*prefix, sys.executable, "-m", "candiag", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)


def wait_until(predicate, timeout_s: float, poll_s: float = 0.05):
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value or time.monotonic() >= deadline:
            return value
        time.sleep(poll_s)


# -- the running robot ------------------------------------------------------------
class RunningDemo:
    """``candiag demo --faults none --keep-running`` in its namespaces."""

    def __init__(self) -> None:
        # short: Unix socket paths are at most 107 bytes
        self.tmpdir = Path(tempfile.mkdtemp(prefix="cdt-"))
        self.out_path = self.tmpdir / "demo.out"
        self.report = self.tmpdir / "left.json"
        env = dict(os.environ, TMPDIR=str(self.tmpdir), PYTHONUNBUFFERED="1",
                   **{netns_helper.NETNS_ENV: "1"})
        cmd = netns_helper.wrap([sys.executable, "-m", "candiag", "demo", "--faults", "none",
                                 "--keep-running"], report=self.report)
        with open(self.out_path, "w") as out:
            self.proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=out,
                                         stderr=subprocess.STDOUT, text=True)
        self.control_socket = self.tmpdir / "candiag-demo.sock"
        self.agent_socket: Path | None = None
        self.workdir: Path | None = None
        self.port: int | None = None

    def output(self) -> str:
        return self.out_path.read_text(errors="replace")

    def wait_up(self) -> None:
        def up() -> bool:
            return "the robot keeps running" in self.output() or self.proc.poll() is not None

        wait_until(up, DEMO_UP_TIMEOUT_S, 0.1)
        text = self.output()
        if self.proc.poll() is not None or "the robot keeps running" not in text:
            raise AssertionError(f"the demo did not come up (exit {self.proc.poll()}):\n{text}")
        head = re.search(r"broker \S+ on 127\.0\.0\.1:(\d+); logs in (\S+)", text)
        sock = re.search(r"candiag status --socket (\S+);", text)
        assert head and sock, text
        self.port, self.workdir = int(head.group(1)), Path(head.group(2))
        self.agent_socket = Path(sock.group(1))
        assert self.agent_socket == self.workdir / "agent.sock"

    def init_pid(self) -> int:
        """The helper, PID 1 inside, as the host sees it (for nsenter)."""
        children = psutil.Process(self.proc.pid).children()
        assert len(children) == 1, children
        return children[0].pid

    def nsenter(self) -> tuple[str, ...]:
        return ("nsenter", "--target", str(self.init_pid()), "--net", "--pid", "--mount", "--")

    def close(self) -> list:
        """Ctrl-C to the demo (through the helper); what it left behind."""
        try:
            if self.proc.poll() is None:
                os.kill(self.init_pid(), signal.SIGINT)
                try:
                    self.proc.wait(timeout=60)
                except subprocess.TimeoutExpired:
                    self.proc.kill()  # --kill-child: the namespace dies with unshare
                    self.proc.wait(timeout=10)
                    raise AssertionError("the demo did not stop within 60 s of SIGINT")
            return json.loads(self.report.read_text()) if self.report.exists() else None
        finally:
            shutil.rmtree(self.tmpdir, ignore_errors=True)


@pytest.fixture(scope="module")
def demo():
    running = RunningDemo()
    try:
        running.wait_up()
        yield running
    finally:
        left = running.close()
    assert left == [], f"the demo left processes behind: {left}"
    assert running.proc.returncode == 130, running.output()  # Ctrl-C ends it


def status(demo: RunningDemo, *args: str) -> tuple[int, dict]:
    proc = candiag("status", "--json", "--socket", str(demo.agent_socket), *args)
    assert proc.returncode in (0, 1), proc.stderr
    return proc.returncode, json.loads(proc.stdout)


def status_until(demo: RunningDemo, code: int, *, timeout_s: float, poll_s: float,
                 also=lambda report: True) -> dict | None:
    """The first report whose ``status`` exits ``code`` (and that passes
    ``also``), or None after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        got, report = status(demo)
        if got == code and also(report):
            return report
        time.sleep(poll_s)
    return None


def _keys(entry: dict, keys: str) -> list[str]:
    return [k for k in keys.split() if k not in entry]


# -- status ------------------------------------------------------------------------
@needs_netns
def test_status_of_a_healthy_robot_exits_0_with_the_documented_report(demo):
    code, report = status(demo)
    assert code == 0, report.get("violated")
    assert _keys(report, "model healthy violated buses nodes services observers agent") == []
    assert report["model"] == "robot" and report["healthy"] is True and report["violated"] == []

    (bus,) = report["buses"]
    assert _keys(bus, "id interface state load_percent frames_per_s error_frames_by_class") == []
    assert (bus["id"], bus["interface"], bus["channel"], bus["state"]) == \
        ("can0", "udp_multicast", MULTICAST_GROUP, "ok")
    # averages since the agent started (the bus came up meanwhile): ~146 frames/s steady
    assert bus["frames_per_s"] > 10 and 0 < bus["load_percent"] < 100
    assert sum(bus["error_frames_by_class"].values()) == 0

    nodes = {n["id"]: n for n in report["nodes"]}
    assert sorted(nodes) == ["drive", "sonar"]
    for node_id, node in zip((2, 3), (nodes["drive"], nodes["sonar"])):
        assert _keys(node, "id node_id nmt_state heartbeat_age_s emcy") == []
        assert node["node_id"] == node_id
        assert node["nmt_state"] == "operational"
        assert 0 <= node["heartbeat_age_s"] < 0.5  # a heartbeat every 100 ms
        assert node["emcy"] is None

    services = {s["id"]: s for s in report["services"]}
    assert sorted(services) == sorted(SERVICES)
    for sid, service in services.items():
        assert _keys(service, "id alive pid threads cpu_percent last_event_s") == [], sid
        assert service["alive"] is True, sid
        assert isinstance(service["pid"], int) and service["threads"] >= 2, sid
    assert services["Motion"]["threads"] >= 6
    assert services["Motion"]["last_event_s"] < 0.5  # MotionDelta every 50 ms
    assert len({s["pid"] for s in services.values()}) == len(SERVICES)

    for observer in report["observers"]:
        assert _keys(observer, "id type state since_s") == [], observer
        assert observer["state"] == "ok", observer
    agent = report["agent"]
    assert _keys(agent, "phase last_diagnosis last_repair") == []
    assert agent["phase"] == "watching"


@needs_netns
def test_status_as_text_exits_0(demo):
    proc = candiag("status", "--socket", str(demo.agent_socket))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "robot" in proc.stdout
    assert not proc.stdout.lstrip().startswith("{")


@needs_netns
def test_status_while_a_fault_is_present_exits_1_and_0_once_repaired(demo):
    before = status(demo)[1]["services"]
    old_pid = next(s["pid"] for s in before if s["id"] == "WorldModel")
    proc = candiag("inject", "kill-worldmodel", "--socket", str(demo.control_socket))
    assert (proc.returncode, proc.stdout.strip()) == (0, "injected: kill-worldmodel"), proc.stderr

    # the agent diagnoses after its settle time (~1 s) and repairs: poll quickly
    broken = status_until(demo, 1, timeout_s=10, poll_s=0.0)
    assert broken is not None, "no status showed the killed WorldModel"
    assert broken["healthy"] is False
    assert {"worldmodel_alive", "world_state"} & set(broken["violated"]), broken["violated"]

    def recovered(report: dict) -> bool:  # not only no violation: every observer ok again
        return report["agent"]["phase"] == "watching" and \
            all(o["state"] == "ok" for o in report["observers"])

    report = status_until(demo, 0, timeout_s=30, poll_s=0.2, also=recovered)
    assert report is not None, "the robot did not recover within 30 s"
    repair = report["agent"]["last_repair"]
    assert (repair["components"], repair["restart"], repair["ok"]) == \
        (["WorldModel"], ["WorldModel"], True), repair
    assert repair["recovered_at"] is not None
    new_pid = next(s["pid"] for s in report["services"] if s["id"] == "WorldModel")
    assert new_pid != old_pid


STALL_S = 5.0  # without the stall detection: {can0, mqtt} restarted (3 s: not always)


@needs_netns
def test_a_stalled_agent_diagnoses_nothing_from_the_time_it_was_stopped(demo):
    """SIGSTOP the agent (the demo's process; the robot's services, nodes
    and broker run on) for STALL_S, then SIGCONT: a paused VM or a debugger
    must not look like the whole robot gone silent."""
    assert status_until(demo, 0, timeout_s=30, poll_s=0.2) is not None, "not healthy to start with"
    log = demo.workdir / "events.jsonl"
    seen = len(_events(log))
    (agent,) = [p for p in psutil.Process(demo.init_pid()).children()
                if "demo" in p.cmdline()]
    agent.send_signal(signal.SIGSTOP)
    try:
        time.sleep(STALL_S)
    finally:
        agent.send_signal(signal.SIGCONT)

    def stalled() -> list[dict]:
        return [e for e in _events(log)[seen:] if e["event"] == "stalled"]

    assert wait_until(stalled, 10), "no stalled event"
    time.sleep(4.0)  # settle time, verification: what the agent would have done by now
    after = _events(log)[seen:]
    first = stalled()[0]
    assert first["source"] == "agent" and first["ms"] >= (STALL_S - 0.5) * 1e3, first
    wrong = [e for e in after if e["event"] in ("plan", "step", "bus restart", "node reinit")
             or (e["event"] == "diagnosis" and e.get("components"))]
    assert wrong == [], wrong
    report = status_until(demo, 0, timeout_s=10, poll_s=0.2)
    assert report is not None and report["agent"]["phase"] == "watching"


FLOOD_PY = """\
import sys, time
import can
can_id, per_s, seconds, dlc = int(sys.argv[1], 0), int(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4])
bus = can.Bus(interface="udp_multicast", channel=sys.argv[5], receive_own_messages=False)
msg = can.Message(arbitration_id=can_id, data=bytes(dlc), is_extended_id=False)
burst, t, end = max(1, per_s // 100), time.monotonic(), time.monotonic() + seconds
while t < end:
    for _ in range(burst):
        bus.send(msg)
    t += 0.01
    time.sleep(max(0.0, t - time.monotonic()))
bus.shutdown()
"""


def flood(demo: RunningDemo, can_id: int, per_s: int, seconds: float, dlc: int) -> subprocess.Popen:
    """A transmitter the model does not name, on the demo's bus (inside its
    network namespace)."""
    return subprocess.Popen([*demo.nsenter(), sys.executable, "-c", FLOOD_PY, hex(can_id), str(per_s),
                             str(seconds), str(dlc), MULTICAST_GROUP], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


@needs_netns
def test_a_flood_of_unknown_ids_is_a_bus_fault_in_status_and_no_repair(demo):
    assert status_until(demo, 0, timeout_s=30, poll_s=0.2) is not None, "not healthy to start with"
    log = demo.workdir / "events.jsonl"
    seen = len(_events(log))
    sender = flood(demo, 0x123, 8000, 6.0, 8)  # 8-byte frames of 123 bits: 197 % of 500 kbit/s
    seen_frames: list[tuple[float, int]] = []  # (uptime_s, frames of 0x123) as status saw them
    try:
        def over(report: dict) -> bool:
            ids = {e["id"]: e["frames"] for e in report["buses"][0].get("ids", [])}
            seen_frames.append((report["uptime_s"], ids.get("0x123", 0)))
            return "can0_state" in report["violated"]

        report = status_until(demo, 1, timeout_s=12, poll_s=0.2, also=over)
    finally:
        _, err = sender.communicate(timeout=30)
    assert sender.returncode == 0, err
    if report is None:  # what the agent received: a starved machine may not carry the flood
        need = 0.95 * 500_000 / 123
        got = max([(n1 - n0) / (t1 - t0) for (t0, n0) in seen_frames for (t1, n1) in seen_frames
                   if t1 - t0 >= 1.0], default=0.0)
        if got < need:
            pytest.skip(f"the flood reached the agent at {got:.0f} frames/s here, not {need:.0f}")
    assert report is not None, "status never showed the flood"
    (bus,) = report["buses"]
    assert bus["state"] == "violated" and bus["detail"].startswith("bus load "), bus
    assert report["healthy"] is False
    assert status_until(demo, 0, timeout_s=15, poll_s=0.2) is not None, "no recovery after the flood"
    after = _events(log)[seen:]
    assert [e for e in after if e["event"] in ("plan", "step", "bus restart")] == []


@needs_netns
def test_a_foreign_sync_flood_restarts_the_can_service_once_then_is_a_permanent_fault(demo):
    """2,000 SYNC frames/s from a node the model does not know: the CAN
    service (SYNC's producer) is restarted once; when that changed
    nothing, can0.foreign (next-ranked) is reported, not restarted."""
    assert status_until(demo, 0, timeout_s=30, poll_s=0.2) is not None, "not healthy to start with"
    log = demo.workdir / "events.jsonl"
    seen = len(_events(log))
    sender = flood(demo, 0x080, 2000, 20.0, 0)
    try:
        def reported() -> bool:
            return any(e["event"] == "permanent fault" for e in _events(log)[seen:]) or \
                sender.poll() is not None

        assert wait_until(reported, 19), "no permanent fault while the flood went on"
        time.sleep(2.0)  # the flood goes on: nothing more is restarted
        after = _events(log)[seen:]
    finally:
        # (ended early: the robot's own services do not stand such a flood for long here)
        sender.terminate()
        _, err = sender.communicate(timeout=30)
    assert sender.returncode in (0, -signal.SIGTERM), err
    plans = [e for e in after if e["event"] == "plan"]
    assert [p["restart"] for p in plans] == [["BehaviorEngine", "CAN", "Motion", "Sonar"]], plans
    assert [e for e in after if e["event"] == "stalled"] == []  # (a stall re-arms: not this test)
    faults = [e for e in after if e["event"] == "permanent fault"]
    assert [(f["component"], f["reason"]) for f in faults] == [("can0.foreign", "not restartable")]
    report = status_until(demo, 0, timeout_s=20, poll_s=0.2)
    assert report is not None, "no recovery after the flood"
    assert "can0.foreign" in report["agent"]["given_up"]


def test_status_without_an_agent_exits_2_with_a_clear_error():
    for args in ((), ("--json",)):
        proc = candiag("status", "--socket", "/nonexistent", *args)
        assert proc.returncode == 2
        assert proc.stdout == ""
        assert proc.stderr.strip() == \
            "error: no agent answers on /nonexistent: No such file or directory"


def test_inject_without_a_demo_exits_2(tmp_path):
    proc = candiag("inject", "kill-worldmodel", "--socket", str(tmp_path / "none.sock"))
    assert proc.returncode == 2
    assert proc.stderr.startswith("error: no agent answers on ")


# -- check ---------------------------------------------------------------------------
def demo_bus_model(path: Path, port: int) -> Path:
    """models/robot.yaml as the demo runs it (candiag.demo.robot.demo_model):
    its bus, its broker port, the services started by this Python (a
    service is found by its command line, the interpreter's name included).
    ``candiag check`` has no option to point it at another bus or broker."""
    doc = yaml.safe_load(ROBOT_YAML.read_text())
    doc["buses"]["can0"].update(interface="udp_multicast", channel=MULTICAST_GROUP)
    doc["brokers"]["mqtt"]["port"] = port
    for node in doc["nodes"].values():
        node["eds"] = str(ROBOT_YAML.parent / node["eds"])
    for service in doc["services"].values():
        service["run"] = [sys.executable, *service["run"][1:]]
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


@needs_netns
def test_check_against_the_running_robot_exits_0(demo, tmp_path):
    model = demo_bus_model(tmp_path / "robot-demo.yaml", demo.port)
    t0 = time.monotonic()
    proc = candiag("check", str(model), "--duration", "2", "--json", prefix=demo.nsenter(),
                   timeout=60)
    took = time.monotonic() - t0
    assert proc.returncode == 0, proc.stdout + proc.stderr
    report = json.loads(proc.stdout)
    assert report["healthy"] is True and report["violated"] == []
    assert "agent" not in report
    assert 2 <= took < 30
    (bus,) = report["buses"]
    assert bus["interface"] == "udp_multicast" and bus["frames_per_s"] > 50
    assert {n["id"]: n["nmt_state"] for n in report["nodes"]} == \
        {"drive": "operational", "sonar": "operational"}
    services = {s["id"]: s for s in report["services"]}
    assert all(services[s]["alive"] for s in SERVICES), services
    # check watched the demo's own services (the namespace holds no others)
    agent_pids = {s["pid"] for s in status(demo)[1]["services"]}
    assert {s["pid"] for s in services.values()} == agent_pids
    assert all(o["state"] == "ok" for o in report["observers"]), \
        [o for o in report["observers"] if o["state"] != "ok"]


@needs_netns
def test_check_finds_the_fault_exits_1(demo, tmp_path):
    """The same check, the broker port wrong: every event and call unseen."""
    model = demo_bus_model(tmp_path / "robot-wrong-port.yaml", 1)
    proc = candiag("check", str(model), "--duration", "2", "--json", prefix=demo.nsenter(),
                   timeout=60)
    assert proc.returncode == 1, proc.stdout + proc.stderr
    report = json.loads(proc.stdout)
    assert report["healthy"] is False
    assert "motion_delta" in report["violated"]
    assert "can0_state" not in report["violated"]  # the bus is fine


# -- the agent killed during a repair --------------------------------------------------
FLAKY_PY = """\
import signal, time
signal.signal(signal.SIGINT, signal.SIG_IGN)  # deaf to SIGINT: a stop waits stop_delays_s[0]
end = time.monotonic() + 0.6
while time.monotonic() < end:                 # works (its CPU time advances) ...
    pass
while True:                                   # ... then hangs
    time.sleep(3600)
"""
BURST, INTERVAL_S, SIGINT_WAIT_S = 2, 300, 3.0


def flaky_model(tmp_path: Path) -> Path:
    script = tmp_path / "flaky.py"
    script.write_text(FLAKY_PY)
    model = tmp_path / "flaky.yaml"
    model.write_text(f"""\
name: flaky
settle_ms: 200
defaults:
  repair:
    stop_delays_s: [{SIGINT_WAIT_S}, 1]
    start_timeout_s: 5
    rate_limit: {{burst: {BURST}, interval_s: {INTERVAL_S}}}
services:
  Flaky: {{run: [{sys.executable}, {script}]}}
observers:
  flaky_alive: {{type: alive, service: Flaky}}
  flaky_progress: {{type: progress, service: Flaky, within_ms: 300}}
""")
    return model


def _events(log: Path) -> list[dict]:
    out = []
    text = log.read_text() if log.exists() else ""
    for line in text.splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            pass
    return out


def _kill_flaky(script: Path) -> None:
    for proc in psutil.process_iter(["cmdline"]):
        if str(script) in (proc.info["cmdline"] or []):
            try:
                proc.kill()
            except psutil.NoSuchProcess:
                pass


def test_an_agent_killed_during_a_repair_keeps_its_log_and_its_rate_limit(tmp_path):
    model = flaky_model(tmp_path)
    log, sock = tmp_path / "events.jsonl", tmp_path / "agent.sock"
    argv = [sys.executable, "-m", "candiag", "run", str(model), "--launch", "--event-log", str(log),
            "--socket", str(sock), "--log-dir", str(tmp_path / "logs")]

    def agent(*extra: str) -> subprocess.Popen:
        return subprocess.Popen([*argv, *extra], cwd=tmp_path, stdout=subprocess.DEVNULL,
                                stderr=open(tmp_path / "agent.err", "a"))

    first = agent()
    try:
        def planned() -> bool:
            return any(e["event"] == "plan" for e in _events(log)) or first.poll() is not None

        assert wait_until(planned, 20), "no repair planned within 20 s"
        assert first.poll() is None, (tmp_path / "agent.err").read_text()
        # the stop waits SIGINT_WAIT_S for a service deaf to SIGINT: ask while it repairs
        proc = candiag("status", "--json", "--socket", str(sock))
        assert proc.returncode == 1, proc.stderr
        assert json.loads(proc.stdout)["agent"]["phase"] == "repairing"
        assert _events(log)[-1]["event"] == "plan"  # still inside the repair
        first.send_signal(signal.SIGKILL)
        first.wait(timeout=10)
        size_at_kill = log.stat().st_size

        second = agent("--stop-on-exit")
        try:
            def gave_up() -> bool:
                return any(e["event"] == "gave up" for e in _events(log)) or \
                    second.poll() is not None

            assert wait_until(gave_up, 30), "the restarted agent never reached the rate limit"
            time.sleep(2.0)  # and plans nothing more afterwards
            assert second.poll() is None, (tmp_path / "agent.err").read_text()
        finally:
            second.send_signal(signal.SIGINT)
            try:
                second.wait(timeout=SIGINT_WAIT_S + 15)  # it stops Flaky: SIGINT, SIGTERM
            except subprocess.TimeoutExpired:
                second.kill()
                second.wait(timeout=10)
                raise
        assert second.returncode == 0, (tmp_path / "agent.err").read_text()
    finally:
        if first.poll() is None:
            first.kill()
            first.wait(timeout=10)
        _kill_flaky(tmp_path / "flaky.py")

    # the log: every line one JSON object; only the line where the first
    # agent died may be torn (then the second agent's first record joined it)
    data = log.read_bytes()
    assert data.endswith(b"\n"), "the second agent's last record has no newline"
    lines = data[:-1].split(b"\n")
    torn = None if data[:size_at_kill].endswith(b"\n") else data[:size_at_kill].count(b"\n")
    bad = [i for i, line in enumerate(lines) if not _record(line)]
    assert bad in ([], [torn]), f"lines {bad} are no JSON records (torn at kill: {torn})"

    def plans(chunk: bytes) -> list[dict]:
        records = [r for r in map(_record, chunk.split(b"\n")) if r]
        return [r for r in records if r["event"] == "plan" and not r.get("dry_run")]

    before, after = plans(data[:size_at_kill]), plans(data[size_at_kill:])
    assert len(before) == 1, before
    every = before + after
    assert all(p["restart"] == ["Flaky"] for p in every), every
    # across both runs, never more repairs than the burst within the interval
    assert len(every) <= BURST, [p["wall"] for p in every]
    assert every[-1]["wall"] - every[0]["wall"] < INTERVAL_S
    events = _events(log)
    given_up = [e for e in events if e["event"] == "gave up"]
    assert [(e["component"], e["burst"]) for e in given_up] == [("Flaky", BURST)]
    assert any(e["event"] == "permanent fault" and e["component"] == "Flaky" for e in events)


def _record(line: bytes) -> dict | None:
    try:
        record = json.loads(line)
    except (json.JSONDecodeError, UnicodeDecodeError):
        return None
    return record if isinstance(record, dict) and "event" in record and "wall" in record else None
