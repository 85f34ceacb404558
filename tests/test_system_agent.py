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
import stat
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import psutil
import pytest
import yaml

from tests import fullfs_helper, netns_helper
from tests.mqtt_fixtures import mosquitto  # noqa: F401  (fixture)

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


def candiag(*args: str, timeout: float = CLI_TIMEOUT_S, prefix: tuple[str, ...] = (),
            env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([*prefix, sys.executable, "-m", "candiag", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout, env=env)


def wait_until(predicate, timeout_s: float, poll_s: float = 0.05):
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value or time.monotonic() >= deadline:
            return value
        time.sleep(poll_s)


# -- the running robot ------------------------------------------------------------
class RunningDemo:
    """``candiag demo --faults none --keep-running [EXTRA...]`` in its namespaces."""

    def __init__(self, *extra: str) -> None:
        # short: Unix socket paths are at most 107 bytes
        self.tmpdir = Path(tempfile.mkdtemp(prefix="cdt-"))
        self.out_path = self.tmpdir / "demo.out"
        self.report = self.tmpdir / "left.json"
        env = dict(os.environ, TMPDIR=str(self.tmpdir), PYTHONUNBUFFERED="1",
                   **{netns_helper.NETNS_ENV: "1"})
        self.env = env  # the demo's: its TMPDIR holds the demo's control socket
        cmd = netns_helper.wrap([sys.executable, "-m", "candiag", "demo", "--faults", "none",
                                 "--keep-running", *extra], report=self.report)
        with open(self.out_path, "w") as out:
            self.proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=out,
                                         stderr=subprocess.STDOUT, text=True)
        self.control_socket = self.tmpdir / f"candiag-{os.geteuid()}" / "demo.sock"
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
    """The first report for which ``candiag status`` exits ``code`` (and
    that passes ``also``), or None after ``timeout_s``. Asked over the control
    socket in this process, as ``status`` asks it: a new ``candiag status``
    takes 0.3 s to start on a quiet machine and over a second on a loaded one,
    longer than a repaired fault lasts. (The command's own exit statuses are
    checked by the other tests here.)"""
    from candiag.agent.control import query

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        report = query(demo.agent_socket, {"cmd": "status"})
        got = 0 if report.get("healthy") else 1  # _do_status's exit status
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
    broken = status_until(demo, 1, timeout_s=10, poll_s=0.02)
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


@needs_netns
def test_status_and_inject_find_the_demo_without_options(demo, tmp_path):
    """The demo's control socket is in a private directory (0700) under its
    TMPDIR; with no agent's socket at the default, status asks the demo."""
    assert stat.S_IMODE(os.stat(demo.control_socket.parent).st_mode) == 0o700
    env = {k: v for k, v in os.environ.items() if k != "CANDIAG_SOCKET"}
    env.update(TMPDIR=str(demo.tmpdir), XDG_RUNTIME_DIR=str(tmp_path))  # no agent's socket there
    proc = candiag("status", "--json", env=env)
    assert proc.returncode in (0, 1), proc.stderr
    assert json.loads(proc.stdout)["model"] == "robot"
    proc = candiag("inject", "preop-sonar", env=env)
    assert (proc.returncode, proc.stdout) == (0, "injected: preop-sonar\n"), proc.stderr
    # the fault reached the robot: the agent repaired the sonar (and the
    # next tests want the robot whole again)
    repaired = status_until(demo, 0, timeout_s=30, poll_s=0.2, also=lambda r: (
        (r["agent"]["last_repair"] or {}).get("components") == ["sonar"]
        and all(o["state"] == "ok" for o in r["observers"])))
    assert repaired is not None, "no repair of the sonar within 30 s"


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
    nothing, can0.foreign (next-ranked) is reported, not restarted.

    The emulated drive and sonar answer every SYNC with their synchronous
    TPDO, as devices do, so the flood can take the bus past its load bound
    (91-95 % seen here, where the nodes kept up with it): the bus, degraded,
    then explains everything alone and is reported with no restart at all,
    which is right too."""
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
    seen_events = [(e["event"], e.get("components") or e.get("component") or e.get("observer"),
                    e.get("detail") or e.get("reason")) for e in after]
    assert [e for e in after if e["event"] == "stalled"] == []  # (a stall re-arms: not this test)
    plans = [e for e in after if e["event"] == "plan"]
    faults = [e for e in after if e["event"] == "permanent fault"]
    # where the nodes' answers to the flood pushed the load over its bound,
    # the bus state is violated too, and a degraded bus explains all of it:
    # reported as well (or alone, where it came first), never restarted
    overloaded = [e["t"] for e in after if e["event"] == "violated" and e["observer"] == "can0_state"
                  and e["detail"].startswith("bus load ")]
    reported = [(f["component"], f["reason"]) for f in faults]
    foreign, degraded = ("can0.foreign", "not restartable"), ("can0", "degraded: not fixed by a restart")
    first = next(e for e in after if e["event"] == "diagnosis" and e["components"])
    if plans:  # the producer first, once
        assert [p["restart"] for p in plans] == [["BehaviorEngine", "CAN", "Motion", "Sonar"]], seen_events
        assert first["components"] in (["CAN"], ["can0"]), seen_events  # (the load may dip again)
        assert reported in ([foreign], [degraded], [foreign, degraded], [degraded, foreign]), seen_events
    else:  # the load over its bound before the first diagnosis: the bus alone
        assert (first["components"], first["modes"]) == (["can0"], {"can0": "degraded"}), seen_events
        assert overloaded and overloaded[0] <= first["t"], seen_events
        assert reported[:1] == [degraded], seen_events
    assert degraded not in reported or overloaded, seen_events
    report = status_until(demo, 0, timeout_s=20, poll_s=0.2)
    assert report is not None, "no recovery after the flood"
    assert reported[0][0] != "can0.foreign" or "can0.foreign" in report["agent"]["given_up"]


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
#: The first agent's stop waits this long for Flaky to take SIGINT: the test asks
#: the agent's status and kills it inside that wait, however slow the machine
#: (a loaded one took over 3 s to start `candiag status`); the second agent's
#: model, the same components, waits SIGINT_WAIT_S.
FIRST_SIGINT_WAIT_S = 60.0


def flaky_model(tmp_path: Path, sigint_wait_s: float = SIGINT_WAIT_S,
                name: str = "flaky.yaml") -> Path:
    script = tmp_path / "flaky.py"
    script.write_text(FLAKY_PY)
    model = tmp_path / name
    model.write_text(f"""\
name: flaky
settle_ms: 200
defaults:
  repair:
    stop_delays_s: [{sigint_wait_s}, 1]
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
    log, sock = tmp_path / "events.jsonl", tmp_path / "agent.sock"

    def agent(model: Path, *extra: str) -> subprocess.Popen:
        argv = [sys.executable, "-m", "candiag", "run", str(model), "--launch", "--event-log",
                str(log), "--socket", str(sock), "--log-dir", str(tmp_path / "logs")]
        return subprocess.Popen([*argv, *extra], cwd=tmp_path, stdout=subprocess.DEVNULL,
                                stderr=open(tmp_path / "agent.err", "a"))

    first = agent(flaky_model(tmp_path, FIRST_SIGINT_WAIT_S, "flaky-first.yaml"))
    try:
        def planned() -> bool:
            return any(e["event"] == "plan" for e in _events(log)) or first.poll() is not None

        assert wait_until(planned, 20), "no repair planned within 20 s"
        assert first.poll() is None, (tmp_path / "agent.err").read_text()
        # the stop waits FIRST_SIGINT_WAIT_S for a service deaf to SIGINT: ask while it repairs
        proc = candiag("status", "--json", "--socket", str(sock))
        assert proc.returncode == 1, proc.stderr
        assert json.loads(proc.stdout)["agent"]["phase"] == "repairing"
        assert _events(log)[-1]["event"] == "plan"  # still inside the repair
        first.send_signal(signal.SIGKILL)
        first.wait(timeout=10)
        size_at_kill = log.stat().st_size

        second = agent(flaky_model(tmp_path), "--stop-on-exit")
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


@pytest.mark.skipif(os.geteuid() != 0, reason="mosquitto drops root only when root starts it")
def test_an_agent_started_again_adopts_the_broker_and_services_the_killed_one_launched(
        tmp_path):
    """Started by root, mosquitto runs as its own user: the agent started
    again after a SIGKILL takes it (and the service) for the ones it
    launched before, by the record of the launch, and launches nothing
    (a second broker failed on the port: ``launch failed: mqtt``)."""
    from candiag.sources.broker import MosquittoBroker, find_mosquitto, free_port

    if find_mosquitto() is None:
        pytest.skip("no mosquitto binary: apt-get install mosquitto")
    broker = MosquittoBroker(free_port(), tmp_path / "broker")
    broker.write_config()
    sleeper = tmp_path / "sleeper.py"
    sleeper.write_text("import time\ntime.sleep(600)\n")
    model = tmp_path / "adopt.yaml"
    model.write_text(yaml.safe_dump({
        "name": "adopt", "settle_ms": 200,
        "brokers": {"mqtt": {"port": broker.port, "run": broker.argv()}},
        "services": {"Sleeper": {"run": [sys.executable, str(sleeper)]}},
        "observers": {"sleeper_alive": {"type": "alive", "service": "Sleeper"}}}))
    log, sock = tmp_path / "events.jsonl", tmp_path / "agent.sock"

    def agent(*extra: str) -> subprocess.Popen:
        return subprocess.Popen(
            [sys.executable, "-m", "candiag", "run", str(model), "--launch", "--event-log",
             str(log), "--socket", str(sock), "--log-dir", str(tmp_path / "logs"), *extra],
            cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=open(tmp_path / "agent.err", "a"))

    def launched() -> dict[str, int]:
        return {e["component"]: e["pid"] for e in _events(log) if e["event"] == "launched"}

    def broker_user() -> int | None:
        try:
            return psutil.Process(launched()["mqtt"]).uids().real
        except (KeyError, psutil.NoSuchProcess):
            return None

    first = agent()
    second = None
    try:
        assert wait_until(lambda: len(launched()) == 2 or first.poll() is not None, 30), \
            (tmp_path / "agent.err").read_text()
        pids = launched()
        assert wait_until(lambda: broker_user() not in (None, 0), 10), "mosquitto kept root"
        first.send_signal(signal.SIGKILL)
        first.wait(timeout=10)
        size_at_kill = log.stat().st_size
        second = agent("--stop-on-exit")
        assert wait_until(lambda: candiag("status", "--socket", str(sock)).returncode == 0, 30), \
            (tmp_path / "agent.err").read_text()
        after = [r for r in map(_record, log.read_bytes()[size_at_kill:].split(b"\n")) if r]
        assert [e["event"] for e in after if "launch" in e["event"]] == [], after
        assert all(psutil.pid_exists(pid) for pid in pids.values())
        proc = candiag("status", "--json", "--socket", str(sock))
        report = json.loads(proc.stdout)
        assert {s["id"]: s.get("pid") for s in report["services"]}["Sleeper"] == pids["Sleeper"]
        second.send_signal(signal.SIGINT)
        assert second.wait(timeout=30) == 0, (tmp_path / "agent.err").read_text()
        # it stopped both at its exit (--stop-on-exit): it had taken them for its own
        assert wait_until(lambda: not any(map(psutil.pid_exists, pids.values())), 10)
    finally:
        for agent_proc in (first, second):
            if agent_proc is not None and agent_proc.poll() is None:
                _stop_agent(agent_proc, sleeper)
        for pid in launched().values():  # what a failed test left: the broker
            try:
                psutil.Process(pid).kill()
            except psutil.NoSuchProcess:
                pass


def _record(line: bytes) -> dict | None:
    try:
        record = json.loads(line)
    except (json.JSONDecodeError, UnicodeDecodeError):
        return None
    return record if isinstance(record, dict) and "event" in record and "wall" in record else None


# -- an agent just started: unknown is not healthy ------------------------------------
def test_status_of_a_just_started_agent_names_the_unknown_and_exits_1_then_0(tmp_path, mosquitto):
    """Nothing published yet on the watched topic: the observer is unknown,
    and status says so (exit 1) until the first event makes it ok (exit 0)."""
    model = tmp_path / "tick.yaml"
    model.write_text(f"""\
name: tick
brokers:
  mqtt: {{host: {mosquitto.host}, port: {mosquitto.port}}}
services:
  Ticker: {{run: [{sys.executable}, -c, "pass"]}}
connections:
  Tick: {{type: event, from: Ticker, to: [], via: mqtt, topic: test/{tmp_path.name}/tick}}
observers:
  tick: {{type: periodic_event, event: Tick, max_gap_ms: 60000}}
""")
    sock = tmp_path / "agent.sock"
    agent = subprocess.Popen([sys.executable, "-m", "candiag", "run", str(model), "--dry-run",
                              "--event-log", str(tmp_path / "events.jsonl"), "--socket", str(sock),
                              "--log-dir", str(tmp_path / "logs")], cwd=tmp_path,
                             stdout=subprocess.DEVNULL, stderr=open(tmp_path / "agent.err", "w"))
    publisher = None
    try:
        assert wait_until(sock.exists, 20), (tmp_path / "agent.err").read_text()
        proc = candiag("status", "--json", "--socket", str(sock))
        assert proc.returncode == 1, proc.stdout + proc.stderr
        report = json.loads(proc.stdout)
        assert (report["healthy"], report["violated"], report["unknown"]) == (False, [], ["tick"])
        text = candiag("status", "--socket", str(sock))
        assert text.returncode == 1 and "NOT HEALTHY: unknown (tick)" in text.stdout

        import paho.mqtt.client as paho
        from paho.mqtt.enums import CallbackAPIVersion

        publisher = paho.Client(CallbackAPIVersion.VERSION2, protocol=paho.MQTTv311)
        publisher.connect(mosquitto.host, mosquitto.port)
        publisher.loop_start()

        seen: list[dict] = []

        def healthy() -> bool:  # (the exit status and the report of one call: on a loaded
            publisher.publish(f"test/{tmp_path.name}/tick", b"{}")  # machine a stall re-arms)
            proc = candiag("status", "--json", "--socket", str(sock))
            seen.append(json.loads(proc.stdout))
            return proc.returncode == 0

        assert wait_until(healthy, 20, 0.2), "status never exited 0 after the first events"
        assert (seen[-1]["healthy"], seen[-1]["unknown"]) == (True, [])
    finally:
        if publisher is not None:
            publisher.disconnect()
            publisher.loop_stop()
        agent.send_signal(signal.SIGINT)
        agent.wait(timeout=20)


# -- a service that hangs: the agent's own faults around it -----------------------------
def hangs_model(tmp_path: Path, *, burst: int, works_s: float = 0.6,
                safe_state: list[str] | None = None) -> tuple[Path, Path]:
    """FLAKY_PY working ``works_s`` then hanging, repaired ``burst`` times
    at most; its script and its model."""
    script = tmp_path / "hangs.py"
    script.write_text(FLAKY_PY.replace("0.6", str(works_s)))
    service: dict = {"run": [sys.executable, str(script)]}
    if safe_state is not None:
        service["repair"] = {"safe_state": safe_state}
    model = tmp_path / "hangs.yaml"
    model.write_text(yaml.safe_dump({
        "name": "hangs", "settle_ms": 200,
        "defaults": {"repair": {"stop_delays_s": [0.2, 0.2], "start_timeout_s": 5,
                                "rate_limit": {"burst": burst, "interval_s": 300}}},
        "services": {"Flaky": service},
        "observers": {"flaky_alive": {"type": "alive", "service": "Flaky"},
                      "flaky_progress": {"type": "progress", "service": "Flaky",
                                         "within_ms": 300}}}))
    return script, model


def _stop_agent(agent: subprocess.Popen, script: Path) -> None:
    agent.send_signal(signal.SIGINT)
    try:
        agent.wait(timeout=30)
    except subprocess.TimeoutExpired:
        agent.kill()
        agent.wait(timeout=10)
    _kill_flaky(script)


# -- the event log on a full disk ---------------------------------------------------
_NO_FULLFS = fullfs_helper.unavailable()


@pytest.mark.skipif(_NO_FULLFS is not None, reason=_NO_FULLFS or "")
def test_an_agent_whose_event_log_fills_the_disk_keeps_repairing_and_writes_it_later(tmp_path):
    """The event log on a tiny tmpfs, filled while a service hangs: the agent
    repairs all the same, says ``event log failed`` (stderr and status),
    and once space is back the log holds every event, in whole lines."""
    script, model = hangs_model(tmp_path, burst=2, works_s=1.5)
    fs, sock, err = tmp_path / "fs", tmp_path / "agent.sock", tmp_path / "agent.err"
    fs.mkdir()
    log = fs / "events.jsonl"
    agent = subprocess.Popen(fullfs_helper.wrap(fs, "256k", [
        sys.executable, "-m", "candiag", "run", str(model), "--launch", "--stop-on-exit",
        "--event-log", str(log), "--socket", str(sock), "--log-dir", str(tmp_path / "logs")]),
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=open(err, "w"))
    try:
        assert wait_until(sock.exists, 20), err.read_text()
        fullfs_helper.fill(agent.pid, fs)

        def agent_report() -> dict:
            proc = candiag("status", "--json", "--socket", str(sock))
            return json.loads(proc.stdout) if proc.stdout else {}

        def repaired_while_full() -> dict | None:
            report = agent_report().get("agent", {})
            failed = report.get("event_log", {}).get("ok") is False
            return report if failed and report.get("last_repair") else None

        during = wait_until(repaired_while_full, 30, 0.2)
        assert during, err.read_text()
        assert during["event_log"]["pending"] > 0
        assert during["last_repair"]["components"] == ["Flaky"]
        text = candiag("status", "--socket", str(sock)).stdout
        assert "event log failed: No space left on device" in text or \
            "event log failed: short write" in text, text
        assert "event log failed: path=" in err.read_text()
        assert agent.poll() is None

        fullfs_helper.free(agent.pid, fs)
        assert wait_until(lambda: agent_report().get("agent", {}).get("event_log", {}).get(
            "pending") == 0, 20, 0.2), err.read_text()
        assert "event log recovered: path=" in err.read_text()
        content = fullfs_helper.inside(agent.pid, ["cat", str(log)]).stdout
    finally:
        _stop_agent(agent, script)
    assert content.endswith("\n")
    records = [json.loads(line) for line in content.splitlines()]  # every line whole
    verbs = [r["event"] for r in records]
    assert verbs[:2] == ["launched", "started"]
    assert "plan" in verbs and "event log recovered" in verbs
    assert verbs.index("plan") < verbs.index("event log recovered")  # written once space was back
    walls = [r["wall"] for r in records if r["event"] != "event log recovered"]
    assert walls == sorted(walls)  # in their order
    assert len(set(content.splitlines())) == len(records)  # none twice


# -- a safe-state command that hangs ------------------------------------------------
def test_a_hanging_safe_state_command_does_not_hold_the_agent(tmp_path):
    """Given up after one repair, the agent runs a safe-state command that
    never ends: status answers meanwhile, with the command running, and
    the agent's observers go on being evaluated."""
    marker = tmp_path / "safe-state.pid"
    script, model = hangs_model(tmp_path, burst=1, safe_state=[
        sys.executable, "-c",
        f"import os, time; open({str(marker)!r}, 'w').write(str(os.getpid())); time.sleep(120)"])
    sock, err = tmp_path / "agent.sock", tmp_path / "agent.err"
    agent = subprocess.Popen([sys.executable, "-m", "candiag", "run", str(model), "--launch",
                              "--stop-on-exit", "--event-log", str(tmp_path / "events.jsonl"),
                              "--socket", str(sock), "--log-dir", str(tmp_path / "logs")],
                             cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=open(err, "w"))
    try:
        assert wait_until(marker.exists, 30), err.read_text()
        first = json.loads(candiag("status", "--json", "--socket", str(sock)).stdout)
        assert first["agent"]["given_up"] == ["Flaky"]
        assert first["agent"]["safe_state"]["Flaky"]["state"] == "running"
        assert "safe state Flaky: running" in candiag("status", "--socket", str(sock)).stdout
        # the loop goes on: the service killed now, its observers still change state
        _kill_flaky(script)

        def noticed() -> dict | None:
            report = json.loads(candiag("status", "--json", "--socket", str(sock)).stdout)
            states = {o["id"]: o["state"] for o in report["observers"]}
            return report if states["flaky_alive"] == "violated" else None

        later = wait_until(noticed, 10, 0.1)
        assert later, "the agent stopped evaluating while its safe-state command ran"
        assert later["agent"]["safe_state"]["Flaky"]["state"] == "running"
        assert agent.poll() is None
    finally:
        _stop_agent(agent, script)
        if marker.exists():
            try:
                os.kill(int(marker.read_text()), signal.SIGKILL)
            except (ProcessLookupError, ValueError):
                pass
    assert agent.returncode == 0, err.read_text()
    assert "safe state still running at exit: components=Flaky" in err.read_text()
