"""The fault matrix: the world misbehaving around the robot, and what the
agent does about it.

Each scenario runs the robot of models/robot.yaml (the demo's: emulated
drive and sonar, the paper's nine services, an MQTT broker) with the agent
as a process of its own (``candiag run MODEL --launch --stop-on-exit``, so
that it can be stopped, frozen and killed), in a private network, PID and
mount namespace of its own (``unshare``, as ``benchmarks/recovery.py``
does): the bus is python-can's udp_multicast on that namespace's loopback,
and frames of foreign transmitters and floods are sent on it by a process
of this benchmark's own. Needs root.

Per scenario the matrix counts:

- **tried**: trials (a run of a scenario is one trial; a stall scenario
  makes ``--stalls`` stalls a run, each a trial);
- **handled**: trials that met the scenario's own judgement (below), and
  always: no wrong repair, no agent crash, and an event log of whole lines
  only;
- **wrong repairs**: each component that a repair plan restarted
  (services stopped and started, CANopen nodes reset by NMT, buses
  restarted: the plan's ``restart`` set) or that the agent launched after
  the robot was up, while the scenario had not broken it. The components
  a scenario breaks are listed with it; their restart set by the paper's
  rule (:func:`candiag.repair.planner.restart_set`: what strongly depends
  on them is restarted with them) is what may be repaired;
- **crashes**: the agent process exiting other than by the benchmark's
  stop (SIGINT at the end, or the SIGKILL of the ``sigkill-repair``
  scenario), a stop that does not exit 0, or a ``Traceback`` in its log.

The scenarios and when a trial is **handled**:

- ``stall-1s``, ``stall-3s``, ``stall-10s`` (breaks nothing): the agent
  frozen (SIGSTOP) for that long and let go (SIGCONT) while the robot is
  healthy. Handled: no diagnosis naming a component and no repair from
  the stall until :data:`STALL_WATCH_S` after it, and the robot healthy
  again (every observer ok) by then.
- ``foreign-sync`` (breaks nothing the agent can repair: the transmitter
  is nobody's in the model): a transmitter of its own sends frames with
  SYNC's id (0x080, DLC 0) at 100 Hz for :data:`DISTURB_S`; the real SYNC
  goes on. Handled: an observer violated while it lasts (the fault is
  seen), and the robot healthy again after it stops (within
  :data:`AFTER_S` + :data:`RECOVER_S`).
- ``foreign-tpdo``: the same on the drive's TPDO1 id (0x182, DLC 8).
- ``flood`` (breaks the bus can0: a restart of the bus is no wrong
  repair): unknown ids (0x7F0-0x7FF) from :data:`FLOOD_SENDERS`
  transmitters, together :data:`FLOOD_RATE` frames/s (the goal:
  :data:`FLOOD_GOAL`) for :data:`DISTURB_S`, each frame packed once in
  python-can's udp_multicast wire format (:func:`frame_sender`); the rate
  reached is printed, with the share of the flood the agent's reader took
  (by its report) and the datagrams the kernel dropped at its sockets.
  Handled: the bus-state observer (its load bound) violated, a report
  asked during the flood saying so, and the robot healthy again after it
  stops (within :data:`AFTER_S` + :data:`RECOVER_S`).
- ``mqtt-oversized`` (breaks nothing): five 2 MiB messages on a watched
  event topic. Handled: the tap's connection kept (no ``channel lost``),
  the robot healthy at the end.
- ``mqtt-retained`` (breaks nothing): a retained 2 MiB message and a
  retained malformed one on watched topics; then a client connects with
  the tap's client id (taken from the broker's log), so that the broker
  closes the tap's connection and the tap, connecting again, is sent both
  as retained messages; cleared after :data:`DISTURB_S`. Handled: that one
  loss of the channel and one ``channel up`` after it, no other, and the
  robot healthy at the end.
- ``mqtt-malformed`` (breaks nothing): payloads no observer can take
  (not JSON, not an object, bytes that are no UTF-8, empty) on every
  topic the tap watches (events, calls' requests and responses), 20 a
  second each for :data:`DISTURB_S`. Handled: as
  ``mqtt-oversized``.
- ``broker-kill`` (breaks mqtt): the broker killed with SIGKILL (the agent
  launched it, so it is the agent's to restart). Handled: the channel up
  again and the robot healthy within :data:`RECOVER_S`.
- ``disk-full`` (breaks WorldModel): the event log on a 256 KiB tmpfs,
  filled; then WorldModel killed. Handled: WorldModel repaired while the
  disk is full (``status``), and once space is back the log holds the
  events of the full period (the plan and the recovery of WorldModel),
  each once, in order, in whole lines.
- ``safe-state-fails``, ``safe-state-hangs``, ``safe-state-missing``
  (break WorldModel): WorldModel's rate limit at one repair, its safe-state
  command exits 3 / sleeps for ever / does not exist; WorldModel killed,
  repaired, killed again. Handled: the agent gives WorldModel up, reports
  the command (``safe state failed``; for the one that hangs: ``running``
  in ``status``), and keeps watching (``status`` answers, the agent alive).
- ``sigkill-repair`` (breaks Motion: BehaviorEngine and Motion may be
  restarted): Motion deadlocked; the agent killed with SIGKILL as soon as
  its repair plan is logged, and started again. Handled: the kill came
  inside the repair (the log of the first agent has the plan, not its
  end), the second agent brings the robot back healthy within
  :data:`RECOVER_S` + :data:`START_S`; the log may hold one torn line,
  where the first agent died, and no other.

Usage: sudo python benchmarks/faults.py [--quick] [--runs N] [--stalls N]
[--scenarios a,b] [--json] [--keep DIR]
(``--quick``: one run of each scenario and two stalls, a few minutes;
``--json``: one object per line, one per scenario with its trials, the
flood's with ``frames_per_s`` and ``taken_share``, then one per run that
failed; ``--keep``: each run's event log, agent log and services' logs in
DIR).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import recovery  # noqa: E402  (the namespaces and the bus inside them)
from candiag.demo.robot import wait_for  # noqa: E402

#: How long a disturbance lasts (foreign transmitters, floods, MQTT junk).
DISTURB_S = 5.0
#: How long after a disturbance the robot may take to be healthy again.
RECOVER_S = 20.0
#: How long after a disturbance its effects are awaited (a diagnosis due
#: after the settle time, the repair it brings) before the robot is judged.
AFTER_S = 2.0
#: How long a stall is watched after the agent is let go.
STALL_WATCH_S = 6.0
#: How long the robot may take to come up.
START_S = 60.0
#: The flood's goal, and the rate its transmitters aim at (above the goal,
#: so that a machine a little busier still reaches it)
FLOOD_GOAL, FLOOD_RATE = 50_000, 55_000
#: The flood's transmitter processes. One sent over 300,000 prepacked
#: frames/s here to sockets that did not read (:func:`frame_sender`;
#: python-can's Bus reached about 22,000 beside the robot); beside it, 55,000
#: cost about a quarter of a core, most of it the kernel's copy to each
#: reader (sendmmsg through ctypes saved nothing), and one alone fell to
#: 51,369 once at machine load 6: two share the machine's cores better.
FLOOD_SENDERS = 2
#: The most frames a transmitter sends at once when it is behind
BURST = 256
#: The flood's ids: none the model knows
FLOOD_IDS = range(0x7F0, 0x800)
#: How often the agent is asked for its report during a disturbance
REPORT_EVERY_S = 1.0
FOREIGN_HZ = 100.0
STALLS_S = {"stall-1s": 1.0, "stall-3s": 3.0, "stall-10s": 10.0}
#: A run's time limit (the 10 s stalls, ten of them, and the robot's start).
RUN_TIMEOUT_S = 600
#: An interpreter option (``-X``, ignored) in the services' command lines:
#: an agent finds a service by command line, and one running the robot's
#: model in the host's PID namespace sees the processes of every namespace
#: below it. Before adoption went by the program's path, an agent of
#: another checkout took the matrix's services for its own and stopped all
#: nine at its exit (seen here while others ran tests); an agent of this
#: checkout (``make demo``) still would, but for the tag.
ADOPT_TAG = "candiag-fault-matrix"
SAFE_STATES = {
    "safe-state-fails": [sys.executable, "-c", "raise SystemExit(3)"],
    "safe-state-hangs": [sys.executable, "-c", "import time; time.sleep(3600)"],
    "safe-state-missing": ["/nonexistent/candiag-safe-state"],
}
MALFORMED = (b"not json", b"[1, 2]", b"\xff\xfe\x00", b"{\"truncated\": ", b"")


@dataclass(frozen=True)
class Scenario:
    name: str
    breaks: tuple[str, ...]


SCENARIOS = (
    *(Scenario(name, ()) for name in STALLS_S),
    Scenario("foreign-sync", ()), Scenario("foreign-tpdo", ()), Scenario("flood", ("can0",)),
    Scenario("mqtt-oversized", ()), Scenario("mqtt-retained", ()), Scenario("mqtt-malformed", ()),
    Scenario("broker-kill", ("mqtt",)), Scenario("disk-full", ("WorldModel",)),
    *(Scenario(name, ("WorldModel",)) for name in SAFE_STATES),
    Scenario("sigkill-repair", ("Motion",)),
)
BY_NAME = {s.name: s for s in SCENARIOS}


# -- inside the namespace: the robot with an agent process -----------------------------
def write_model(bus, broker_argv: list[str], port: int, path: Path,
                repair: dict | None = None) -> Path:
    """models/robot.yaml for ``candiag run``: on ``bus``, the broker run
    by the agent, the services started with this Python and
    :data:`ADOPT_TAG` (the services' environment comes from the agent's:
    :meth:`AgentRobot.env`), and ``repair`` added to WorldModel's repair
    settings."""
    import yaml

    from candiag.demo.robot import ROBOT_YAML

    doc = yaml.safe_load(ROBOT_YAML.read_text())
    doc["buses"]["can0"].update(interface=bus.interface, channel=bus.channel)
    doc["brokers"]["mqtt"].update(port=port, run=list(broker_argv), backend="process")
    for node in doc["nodes"].values():
        node["eds"] = str(ROBOT_YAML.parent / node["eds"])
    for service in doc["services"].values():
        if service["run"][0] in ("python3", "python"):
            service["run"][:1] = [sys.executable, "-X", ADOPT_TAG]
    if repair:
        doc["services"]["WorldModel"]["repair"] = repair
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


class AgentRobot:
    """The demo's robot with ``candiag run`` as the agent's process."""

    def __init__(self, bus, workdir: Path, *, log_dir: Path | None = None,
                 repair: dict | None = None) -> None:
        from candiag.sources.broker import free_port, make_broker

        self.bus, self.workdir = bus, workdir
        self.port = free_port()
        broker = make_broker(self.port, workdir / "broker")
        broker.write_config()
        self.broker_argv = broker.argv()
        self.model = write_model(bus, self.broker_argv, self.port, workdir / "robot.yaml", repair)
        self.log = (log_dir or workdir) / "events.jsonl"
        self.sock = workdir / "agent.sock"
        self.err = workdir / "agent.err"
        self.emulator: subprocess.Popen | None = None
        self.agent: subprocess.Popen | None = None
        self.crashes: list[str] = []
        self._publisher = None

    def env(self) -> dict[str, str]:
        return dict(os.environ, CANDIAG_MQTT_HOST="127.0.0.1", CANDIAG_MQTT_PORT=str(self.port),
                    CANDIAG_CAN_INTERFACE=self.bus.interface, CANDIAG_CAN_CHANNEL=self.bus.channel)

    def start(self) -> None:
        from candiag.demo.robot import ROBOT_YAML, start_emulator

        self.emulator = start_emulator(ROBOT_YAML, self.bus, self.workdir)
        self.start_agent()

    def start_agent(self) -> None:
        self.agent = subprocess.Popen(
            [sys.executable, "-m", "candiag", "run", str(self.model), "--launch", "--stop-on-exit",
             "--event-log", str(self.log), "--socket", str(self.sock),
             "--log-dir", str(self.workdir / "logs")],
            cwd=self.workdir, env=self.env(), stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL, stderr=open(self.err, "ab"))

    def alive(self) -> bool:
        """Whether the agent runs; an agent that exited is a crash."""
        if self.agent is None or self.agent.poll() is None:
            return self.agent is not None
        self.crashes.append(f"the agent exited by itself: exit {self.agent.returncode}")
        self.agent = None
        return False

    def kill_agent(self) -> None:
        assert self.agent is not None
        self.agent.send_signal(signal.SIGKILL)
        self.agent.wait(timeout=10)
        self.agent = None

    def stop_agent(self) -> None:
        """The benchmark's stop: SIGINT; anything but exit 0 is a crash."""
        if not self.alive():
            return
        assert self.agent is not None
        self.agent.send_signal(signal.SIGINT)
        try:
            code = self.agent.wait(timeout=60)
        except subprocess.TimeoutExpired:
            self.agent.kill()
            code = self.agent.wait(timeout=10)
            self.crashes.append("the agent did not stop within 60 s of SIGINT")
        if code != 0:
            self.crashes.append(f"the agent's stop exited {code}")
        self.agent = None

    def close(self) -> None:
        from candiag.demo.robot import stop_emulator

        if self._publisher is not None:
            self._publisher.loop_stop()
            self._publisher.disconnect()
        self.stop_agent()
        if self.emulator is not None:
            stop_emulator(self.emulator)
        text = self.err.read_text(errors="replace") if self.err.exists() else ""
        if "Traceback" in text:
            self.crashes.append("a traceback in the agent's log")

    # -- what the agent says ----------------------------------------------------------
    def status(self) -> dict | None:
        from candiag.agent.control import query
        from candiag.errors import CandiagError

        try:
            return query(self.sock, {"cmd": "status"}, timeout=3.0)
        except CandiagError:
            return None

    def healthy(self) -> bool:
        report = self.status()
        return bool(report and report.get("healthy"))

    def wait_healthy(self, timeout_s: float) -> bool:
        return wait_for(lambda: self.alive() and self.healthy(), timeout_s, 0.2)

    def events(self, since: float = float("-inf")) -> list[dict]:
        from candiag.agent.eventlog import read_events

        return [e for e in read_events(self.log) if e.get("t", 0.0) >= since]

    def pid(self, component: str) -> int | None:
        report = self.status() or {}
        return next((s.get("pid") for s in report.get("services", []) if s["id"] == component),
                    None)

    def publisher(self):
        """A paho client of the benchmark's own on the robot's broker."""
        import paho.mqtt.client as mqtt

        if self._publisher is None:
            client = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, protocol=mqtt.MQTTv311,
                                 client_id=f"candiag-faults-{os.getpid()}")
            client.connect("127.0.0.1", self.port)
            client.loop_start()
            if not wait_for(client.is_connected, 10):
                raise SystemExit("error: the benchmark's publisher could not connect")
            self._publisher = client
        return self._publisher

    def publish(self, topic: str, payload: bytes, retain: bool = False) -> None:
        self.publisher().publish(topic, payload, qos=1, retain=retain).wait_for_publish(timeout=10)

    def topics(self) -> list[str]:
        """Every topic the agent's tap watches: events, calls' requests and
        responses."""
        from candiag.model import load_model
        from candiag.sources.channel import call_pair, watched_topics

        events, calls = watched_topics(load_model(self.model), "mqtt")
        return [*events, *(t for call in calls for t in call_pair(call))]

    def take_over_tap(self) -> None:
        """Connect with the agent's tap's client id (from the broker's log):
        the broker closes the tap's connection (MQTT 3.1.1, 3.1.4), and
        the tap connects again."""
        import re
        import socket

        from candiag.sources import mqttwire

        log = (self.workdir / "logs" / "mqtt.log").read_text(errors="replace")
        ids = re.findall(r" as (candiag-tap-[0-9a-f-]+)", log)
        if not ids:
            raise SystemExit("error: no tap client id in the broker's log")
        with socket.create_connection(("127.0.0.1", self.port), timeout=5) as sock:
            sock.sendall(mqttwire.connect(ids[-1], 10))
            sock.recv(4)  # CONNACK
            sock.sendall(mqttwire.disconnect())

    def bus_state_observer(self) -> str:
        """The bus-state observer of the robot's bus (the load bound's)."""
        from candiag.model import load_model

        model = load_model(self.model)
        return next(name for name, spec in model.observers.items()
                    if spec.type.value == "bus_state")

    def unwell(self) -> dict:
        """What the last status names violated or unknown."""
        report = self.status() or {}
        return {"violated": report.get("violated"), "unknown": report.get("unknown")}


def reap_orphans(keep: Callable[[], set[int]], stop: threading.Event) -> None:
    """As PID 1 of the namespace: reap the ended processes that are not
    this benchmark's own children (the services of a killed agent end
    here), leaving those of ``keep`` to their Popen."""
    import psutil

    me = psutil.Process()
    while not stop.wait(0.2):
        for child in me.children():
            try:
                if child.pid not in keep() and child.status() == psutil.STATUS_ZOMBIE:
                    os.waitpid(child.pid, os.WNOHANG)
            except (psutil.NoSuchProcess, ChildProcessError):
                pass


# -- judging ------------------------------------------------------------------------
def repairs(events: list[dict]) -> list[str]:
    """Every component a repair restarted (a plan's restart set) or the
    agent launched, one entry per occurrence."""
    out: list[str] = []
    for e in events:
        if e["event"] == "plan" and not e.get("dry_run"):
            out += e.get("restart", [])
        elif e["event"] == "launched":
            out.append(e["component"])
    return out


def allowed(model_path: Path, breaks: tuple[str, ...]) -> set[str]:
    """What a scenario that breaks ``breaks`` may have repaired."""
    from candiag.model import load_model
    from candiag.repair.planner import restart_set

    return restart_set(load_model(model_path), breaks) | set(breaks) if breaks else set()


def torn_lines(path: Path) -> list[int]:
    """The numbers of the lines of the event log that are no whole record
    (a last line without its newline is one)."""
    lines = (path.read_bytes() if path.exists() else b"").split(b"\n")
    tail = lines.pop()  # b"" where the log ends with a newline
    bad = [i for i, line in enumerate(lines) if _record(line) is None]
    return bad + ([len(lines)] if tail else [])


def _record(line: bytes) -> dict | None:
    try:
        record = json.loads(line)
    except (json.JSONDecodeError, UnicodeDecodeError):
        return None
    return record if isinstance(record, dict) and "event" in record else None


def trial(robot: AgentRobot, scenario: Scenario, t0: float, ok: bool, why: str,
          torn_allowed: int = 0, **extra) -> dict:
    """One trial's verdict from the events since ``t0``."""
    events = robot.events(t0)
    may = allowed(robot.model, scenario.breaks)
    wrong = [c for c in repairs(events) if c not in may]
    torn = torn_lines(robot.log)
    alive = robot.alive()
    reasons = [why] if not ok else []
    if wrong:
        reasons.append(f"wrong repairs: {','.join(wrong)}")
    if len(torn) > torn_allowed:
        reasons.append(f"torn log lines: {torn}")
    if not alive:
        reasons.append("agent not running")
    verbs: dict[str, int] = {}
    for e in events:
        verbs[e["event"]] = verbs.get(e["event"], 0) + 1
    return {"handled": ok and not wrong and len(torn) <= torn_allowed and alive,
            "wrong": wrong, "why": "; ".join(reasons), "events": verbs, **extra}


# -- the scenarios --------------------------------------------------------------------
def run_stalls(robot: AgentRobot, scenario: Scenario, stalls: int) -> list[dict]:
    seconds = STALLS_S[scenario.name]
    out = []
    for _ in range(stalls):
        if not robot.wait_healthy(RECOVER_S):
            out.append({"handled": False, "wrong": [], "why": "not healthy before the stall"})
            continue
        assert robot.agent is not None
        t0 = time.monotonic()
        robot.agent.send_signal(signal.SIGSTOP)
        time.sleep(seconds)
        robot.agent.send_signal(signal.SIGCONT)
        time.sleep(STALL_WATCH_S)
        healthy = robot.healthy()
        named = [e["components"] for e in robot.events(t0)
                 if e["event"] == "diagnosis" and e.get("components")]
        ok = healthy and not named
        why = (f"diagnoses after the stall: {named}" if named else "") + \
            ("" if healthy else f" not healthy after the stall: {robot.unwell()}")
        out.append(trial(robot, scenario, t0, ok, why.strip(),
                         stalled_events=sum(e["event"] == "stalled" for e in robot.events(t0))))
    return out


def transmit(bus, can_id: int, dlc: int, rate: float, span: int = 1) -> subprocess.Popen:
    """A transmitter process of the benchmark's own on the robot's bus, for
    DISTURB_S (:func:`child_transmit`)."""
    spec = {"interface": bus.interface, "channel": bus.channel, "id": can_id, "span": span,
            "dlc": dlc, "rate": rate, "seconds": DISTURB_S}
    return subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--transmit",
                             json.dumps(spec)], stdout=subprocess.PIPE, text=True)


def frame_sender(spec: dict, frames: list) -> tuple[Callable[[int], object], Callable[[], None]]:
    """A function that sends ``frames[i]`` on the bus of ``spec``, and one
    that closes it. On udp_multicast each frame is packed once, by
    python-can's own ``pack_message`` (its wire format: one msgpack'd
    message a datagram, whose timestamp the receiver replaces), and sent on
    a plain UDP socket connected to the group, which is no member of it:
    python-can's Bus packs every frame again (a dict, msgpack: most of its
    cost) and, a member of the group itself, is sent a copy of each. Its
    errors are ``OSError``s. Elsewhere through python-can's Bus."""
    import can

    if spec["interface"] != "udp_multicast":
        bus = can.Bus(interface=spec["interface"], channel=spec["channel"],
                      receive_own_messages=False)
        return (lambda i: bus.send(frames[i])), bus.shutdown
    import inspect
    import socket

    from can.interfaces.udp_multicast import UdpMulticastBus
    from can.interfaces.udp_multicast.utils import pack_message

    port = inspect.signature(UdpMulticastBus.__init__).parameters["port"].default  # the robot's
    datagrams = [pack_message(frame) for frame in frames]
    family = socket.getaddrinfo(spec["channel"], port, type=socket.SOCK_DGRAM)[0][0]
    sock = socket.socket(family, socket.SOCK_DGRAM)
    one_hop = (socket.IPPROTO_IP, socket.IP_MULTICAST_TTL) if family == socket.AF_INET else \
        (socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_HOPS)
    sock.setsockopt(*one_hop, 1)  # as python-can's: never past this namespace's loopback
    sock.connect((spec["channel"], port))
    send = sock.send
    return (lambda i: send(datagrams[i])), sock.close


def child_transmit(spec: dict) -> int:
    """Send frames at up to ``rate`` a second for ``seconds``; the ids
    from ``id`` to ``id + span - 1`` in turn, each time what is due since
    the last (at most :data:`BURST` at once). Prints what it sent."""
    import can

    span = int(spec.get("span", 1))
    frames = [can.Message(arbitration_id=spec["id"] + i, data=bytes(spec["dlc"]),
                          is_extended_id=False) for i in range(span)]
    send, close = frame_sender(spec, frames)
    rate = spec["rate"]
    sent = errors = 0
    start = time.monotonic()
    end = start + spec["seconds"]
    try:
        while True:
            now = time.monotonic()
            if now >= end:
                break
            due = min(int((now - start) * rate) + 1, sent + BURST)
            if due <= sent:
                time.sleep(min(start + due / rate - now, end - now))
                continue
            while sent < due:
                try:
                    send(sent % span)
                    sent += 1
                except (can.CanError, OSError):
                    errors += 1
                    break
    finally:
        close()
    wall = time.monotonic() - start
    print(json.dumps({"sent": sent, "errors": errors, "seconds": round(wall, 3),
                      "rate": round(sent / wall, 1), "cpu_s": round(time.process_time(), 2),
                      "start": start}))
    return 0


def flood_frames(report: dict | None) -> int | None:
    """How many frames of the flood's ids the agent's reader took, by its
    report (None: no report)."""
    if report is None:
        return None
    return sum(entry["frames"] for bus in report.get("buses", []) for entry in bus.get("ids", [])
               if int(entry["id"], 16) in FLOOD_IDS)


def socket_drops(pid: int) -> int | None:
    """The datagrams the kernel dropped at the UDP sockets of process
    ``pid`` (a full receive buffer: a reader behind), from this
    namespace's ``/proc/net/udp``; None if they cannot be read."""
    try:
        inodes = {os.readlink(f"/proc/{pid}/fd/{fd}") for fd in os.listdir(f"/proc/{pid}/fd")}
        rows = Path("/proc/net/udp").read_text().splitlines()[1:]
    except OSError:
        return None
    # sl local rem st tx:rx tr:when retrnsmt uid timeout inode ref pointer drops
    return sum(int(row.split()[-1]) for row in rows if f"socket:[{row.split()[9]}]" in inodes)


def run_disturbance(robot: AgentRobot, scenario: Scenario) -> dict:
    """A foreign transmitter, or a flood from FLOOD_SENDERS, for DISTURB_S.
    While it lasts the agent is asked for its report every
    :data:`REPORT_EVERY_S`. A flood is handled only if the bus-state
    observer (the load bound) was violated and a report during the flood
    said so (not healthy, the observer among the violated); with it the
    frames of the flood the agent's reader took, beside those sent, and
    the datagrams the kernel dropped at the agent's sockets."""
    flood = scenario.name == "flood"
    before = flood_frames(robot.status()) if flood else None
    dropped = socket_drops(robot.agent.pid) if flood and robot.agent is not None else None
    t0 = time.monotonic()
    if flood:
        span = len(FLOOD_IDS) // FLOOD_SENDERS
        procs = [transmit(robot.bus, FLOOD_IDS[i * span], 8, FLOOD_RATE / FLOOD_SENDERS,
                          span=span) for i in range(FLOOD_SENDERS)]
    else:
        can_id, dlc = (0x080, 0) if scenario.name == "foreign-sync" else (0x182, 8)
        procs = [transmit(robot.bus, can_id, dlc, FOREIGN_HZ)]
    state = robot.bus_state_observer()
    reports = []  # (asked at, took s, violated) while it lasts
    while any(proc.poll() is None for proc in procs):
        asked = time.monotonic()
        report = robot.status()
        reports.append((asked, round(time.monotonic() - asked, 2),
                        None if report is None else report.get("violated", [])))
        time.sleep(max(0.0, asked + REPORT_EVERY_S - time.monotonic()))
    answers = [proc.communicate(timeout=60)[0].strip() for proc in procs]
    each = [json.loads(out.splitlines()[-1]) for out in answers if out]
    sent = {"senders": len(procs), "sent": sum(a["sent"] for a in each),
            "errors": sum(a["errors"] for a in each), "rate": sum(a["rate"] for a in each),
            "cpu_s": round(sum(a["cpu_s"] for a in each), 2)}
    time.sleep(AFTER_S)  # a diagnosis still due comes, and counts
    events = robot.events(t0)
    seen_at = [e.get("at", e["t"]) for e in events
               if e["event"] == "violated" and (not flood or e["observer"] == state)]
    seen = bool(seen_at)
    reported = not flood or any(state in (violated or ()) for _, _, violated in reports)
    healthy = robot.wait_healthy(RECOVER_S)
    # times from the first transmitter's first frame (the clock is the same: monotonic)
    begun = min((a["start"] for a in each), default=t0)
    extra: dict = {"sent": sent, "reports": [(round(at - begun, 2), took, violated)
                                             for at, took, violated in reports]}
    if seen_at:
        extra["violated_after_s"] = round(min(seen_at) - begun, 2)
    if flood:
        taken = flood_frames(robot.status())
        if taken is not None and before is not None:
            extra["taken"] = {"frames": taken - before,
                              "share": round((taken - before) / max(1, sent["sent"]), 3)}
        now_dropped = socket_drops(robot.agent.pid) if robot.agent is not None else None
        if now_dropped is not None and dropped is not None:
            extra["dropped_at_agent"] = now_dropped - dropped
    why = " ".join(w for w, bad in (("nothing noticed;", not seen),
                                    ("no report during it said so;", not reported),
                                    (f"not healthy {RECOVER_S:g} s after;", not healthy),
                                    (f"{len(procs) - len(each)} transmitters said nothing;",
                                     len(each) < len(procs))) if bad)
    return trial(robot, scenario, t0, seen and reported and healthy, why, **extra)


def run_mqtt(robot: AgentRobot, scenario: Scenario) -> dict:
    t0 = time.monotonic()
    big = b"x" * (2 * 2**20)
    topics = robot.topics()
    if scenario.name == "mqtt-oversized":
        for _ in range(5):
            robot.publish(topics[0], big)
            time.sleep(DISTURB_S / 5)
    elif scenario.name == "mqtt-retained":
        retained = (topics[1], topics[-1])  # an event, a call's response
        robot.publish(retained[0], big, retain=True)
        robot.publish(retained[1], MALFORMED[0], retain=True)
        time.sleep(1.0)
        robot.take_over_tap()  # its reconnect gets both again, as retained messages
        time.sleep(DISTURB_S)
        for topic in retained:
            robot.publish(topic, b"", retain=True)  # an empty retained message clears it
    else:
        end = time.monotonic() + DISTURB_S
        i = 0
        while time.monotonic() < end:
            for topic in topics:
                robot.publisher().publish(topic, MALFORMED[i % len(MALFORMED)], qos=0)
            i += 1
            time.sleep(0.05)
    time.sleep(AFTER_S)
    events = robot.events(t0)
    lost = sum(e["event"] == "channel lost" for e in events)
    up = sum(e["event"] == "channel up" for e in events)
    healthy = robot.wait_healthy(RECOVER_S)
    report = robot.status() or {}
    losses = 1 if scenario.name == "mqtt-retained" else 0  # the take-over's
    why = " ".join(w for w, bad in ((f"channel lost {lost} times;", lost != losses),
                                    (f"channel up {up} times;", up != losses),
                                    ("not healthy;", not healthy)) if bad)
    return trial(robot, scenario, t0, healthy and lost == up == losses, why,
                 malformed=(report.get("channel") or {}).get("mqtt", {}).get("malformed"))


def _broker_pid(robot: AgentRobot) -> int | None:
    import psutil

    for proc in psutil.process_iter(["cmdline"]):
        if (proc.info["cmdline"] or []) == robot.broker_argv:
            return proc.pid
    return None


def run_broker_kill(robot: AgentRobot, scenario: Scenario) -> dict:
    pid = _broker_pid(robot)
    if pid is None:
        return {"handled": False, "wrong": [], "why": "no broker process found"}
    t0 = time.monotonic()
    os.kill(pid, signal.SIGKILL)
    lost = bool(wait_for(lambda: any(e["event"] == "channel lost" for e in robot.events(t0)),
                     RECOVER_S, 0.1))
    up = bool(wait_for(lambda: any(e["event"] == "channel up" for e in robot.events(t0)),
                   RECOVER_S, 0.1))
    healthy = robot.wait_healthy(RECOVER_S)
    why = " ".join(w for w, bad in (("the loss never noticed;", not lost),
                                    ("channel never up again;", not up),
                                    ("not healthy;", not healthy)) if bad)
    return trial(robot, scenario, t0, lost and healthy and up, why, **robot.unwell())


def _kill(robot: AgentRobot, component: str) -> bool:
    pid = robot.pid(component)
    if pid is None:
        return False
    try:
        os.kill(pid, signal.SIGKILL)
    except ProcessLookupError:
        return False
    return True


def run_disk_full(robot: AgentRobot, scenario: Scenario, fs: Path) -> dict:
    fill = fs / "fill"
    with open(fill, "ab", buffering=0) as f:
        try:
            while True:
                f.write(b"x" * 4096)
        except OSError:
            pass
    t0 = time.monotonic()
    if not _kill(robot, "WorldModel"):
        return {"handled": False, "wrong": [], "why": "WorldModel not running"}

    def repaired_while_full() -> bool:
        agent = (robot.status() or {}).get("agent", {})
        return agent.get("event_log", {}).get("ok") is False and \
            (agent.get("last_repair") or {}).get("components") == ["WorldModel"]

    during = bool(wait_for(repaired_while_full, RECOVER_S, 0.2))
    robot.wait_healthy(RECOVER_S)
    fill.unlink()
    written = bool(wait_for(lambda: ((robot.status() or {}).get("agent", {}).get("event_log", {})
                                 .get("pending") == 0), RECOVER_S, 0.2))
    events = robot.events(t0)
    verbs = [e["event"] for e in events]
    lines = robot.log.read_bytes().splitlines()
    kept = "plan" in verbs and "recovered" in verbs and "event log recovered" in verbs and \
        verbs.index("plan") < verbs.index("event log recovered")
    walls = [e["wall"] for e in events if e["event"] != "event log recovered"]
    once = len(set(lines)) == len(lines) and walls == sorted(walls)
    why = " ".join(w for w, bad in (("not repaired while full;", not during),
                                    ("ring never written;", not written),
                                    ("full period's events missing;", not kept),
                                    ("events twice or out of order;", not once)) if bad)
    return trial(robot, scenario, t0, during and written and kept and once, why)


def run_safe_state(robot: AgentRobot, scenario: Scenario) -> dict:
    t0 = time.monotonic()
    if not _kill(robot, "WorldModel"):
        return {"handled": False, "wrong": [], "why": "WorldModel not running"}
    wait_for(lambda: any(e["event"] == "recovered" for e in robot.events(t0)), RECOVER_S, 0.2)
    wait_for(lambda: robot.pid("WorldModel"), 10, 0.2)
    _kill(robot, "WorldModel")
    gave_up = bool(wait_for(lambda: any(e["event"] == "permanent fault" for e in robot.events(t0)),
                        RECOVER_S, 0.2))
    if scenario.name == "safe-state-hangs":
        def reported() -> bool:
            state = (robot.status() or {}).get("agent", {}).get("safe_state", {})
            return state.get("WorldModel", {}).get("state") == "running"
    else:
        def reported() -> bool:
            return any(e["event"] == "safe state failed" for e in robot.events(t0))
    told = bool(wait_for(reported, 40, 0.2))
    time.sleep(1.0)
    answers = robot.status() is not None
    why = " ".join(w for w, bad in (("never gave up;", not gave_up),
                                    ("safe state not reported;", not told),
                                    ("status does not answer;", not answers)) if bad)
    return trial(robot, scenario, t0, gave_up and told and answers, why)


def run_sigkill(robot: AgentRobot, scenario: Scenario) -> dict:
    t0 = time.monotonic()
    robot.publish("candiag/inject/Motion", json.dumps({"fault": "deadlock"}).encode())
    planned = wait_for(lambda: any(e["event"] == "plan" for e in robot.events(t0)), RECOVER_S, 0.02)
    if not planned:
        return trial(robot, scenario, t0, False, "no repair planned")
    robot.kill_agent()
    verbs = [e["event"] for e in robot.events(t0)]
    in_repair = "repaired" not in verbs and "repair failed" not in verbs
    robot.start_agent()
    healthy = robot.wait_healthy(RECOVER_S + START_S)
    why = " ".join(w for w, bad in (("killed after the repair had ended;", not in_repair),
                                    ("not healthy after the restart;", not healthy)) if bad)
    return trial(robot, scenario, t0, in_repair and healthy, why, torn_allowed=1)


# -- a run of one scenario, inside its namespace -----------------------------------------
def record_bus(bus, path: Path) -> Callable[[], None]:
    """Every frame on the robot's bus into ``path`` (python-can's ASC
    writer, its own Bus and Notifier) until the function returned is
    called: with ``--keep``, what a foreign transmitter's trial saw, for
    ``candiag replay`` or a look at the cadence."""
    import can

    listener = can.Bus(interface=bus.interface, channel=bus.channel, receive_own_messages=False)
    writer = can.ASCWriter(str(path))
    notifier = can.Notifier(listener, [writer])

    def stop() -> None:
        notifier.stop()
        writer.stop()
        listener.shutdown()

    return stop


def child_run(name: str, stalls: int, keep: Path | None) -> int:
    scenario = BY_NAME[name]
    bus = recovery._bus()
    workdir = Path(tempfile.mkdtemp(prefix="candiag-faults-"))
    log_dir = None
    if name == "disk-full":
        log_dir = workdir / "fs"
        log_dir.mkdir()
        subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k,mode=0755", "tmpfs",
                        str(log_dir)], check=True)  # this namespace's own mount table
    repair = None
    if name in SAFE_STATES:
        repair = {"rate_limit": {"burst": 1, "interval_s": 300}, "safe_state": SAFE_STATES[name]}
    robot = AgentRobot(bus, workdir, log_dir=log_dir, repair=repair)
    stop = threading.Event()
    reaper = threading.Thread(target=reap_orphans, daemon=True, args=(
        lambda: {p.pid for p in (robot.agent, robot.emulator) if p is not None}, stop))
    reaper.start()
    trials: list[dict] = []
    try:
        robot.start()
        if not robot.wait_healthy(START_S):
            print(json.dumps({"scenario": name, "error": "the robot did not come up healthy",
                              "crashes": robot.crashes}))
            return 0
        if name in STALLS_S:
            trials = run_stalls(robot, scenario, stalls)
        elif name in ("foreign-sync", "foreign-tpdo", "flood"):
            recording = record_bus(bus, workdir / "bus.asc") if keep is not None and \
                name != "flood" else None
            try:
                trials = [run_disturbance(robot, scenario)]
            finally:
                if recording is not None:
                    recording()
        elif name.startswith("mqtt-"):
            trials = [run_mqtt(robot, scenario)]
        elif name == "broker-kill":
            trials = [run_broker_kill(robot, scenario)]
        elif name == "disk-full":
            assert log_dir is not None
            trials = [run_disk_full(robot, scenario, log_dir)]
        elif name in SAFE_STATES:
            trials = [run_safe_state(robot, scenario)]
        elif name == "sigkill-repair":
            trials = [run_sigkill(robot, scenario)]
    finally:
        robot.close()
        stop.set()
        if keep is not None:  # the event log, the agent's log, the services' logs
            shutil.copytree(workdir, keep / f"{name}-{os.getpid()}-{int(time.time())}",
                            ignore=shutil.ignore_patterns("*.sock", "fill"))
        if log_dir is not None:
            subprocess.run(["umount", "-l", str(log_dir)], check=False)
        shutil.rmtree(workdir, ignore_errors=True)
    if robot.crashes:
        for t in trials:
            t["handled"] = False
        if trials:
            trials[-1]["why"] = "; ".join(filter(None, [trials[-1]["why"], *robot.crashes]))
    print(json.dumps({"scenario": name, "trials": trials, "crashes": robot.crashes}))
    return 0


# -- outside --------------------------------------------------------------------------
def summarize(name: str, answers: list[dict]) -> dict:
    trials = [t for a in answers for t in a.get("trials", [])]
    out = {"scenario": name, "breaks": list(BY_NAME[name].breaks), "tried": len(trials),
           "handled": sum(t["handled"] for t in trials),
           "wrong_repairs": sum(len(t["wrong"]) for t in trials),
           "wrongly_repaired": sorted({c for t in trials for c in t["wrong"]}),
           "crashes": sum(len(a.get("crashes", [])) for a in answers),
           "errors": [a["error"] for a in answers if "error" in a],
           "why": sorted({t["why"] for t in trials if t["why"]}), "trials": trials}
    rates = [t["sent"]["rate"] for t in trials if t.get("sent", {}).get("rate")]
    if rates:
        out["frames_per_s"] = {"min": min(rates), "max": max(rates)}
    shares = [t["taken"]["share"] for t in trials if "taken" in t]
    if shares:
        out["taken_share"] = {"min": min(shares), "max": max(shares)}
    return out


def print_table(summaries: list[dict], failures: list[str]) -> None:
    head = ("scenario", "tried", "handled", "wrong repairs", "crashes", "note")
    lines = [head]
    for s in summaries:
        note = ", ".join(s["wrongly_repaired"])
        if "frames_per_s" in s:
            note = f"{s['frames_per_s']['min']:,.0f}-{s['frames_per_s']['max']:,.0f} frames/s" + \
                (f", the agent took {s['taken_share']['min']:.0%}-{s['taken_share']['max']:.0%}"
                 if "taken_share" in s else "") + (f"; {note}" if note else "")
        if s["errors"]:
            note = "; ".join(s["errors"])
        lines.append((s["scenario"], str(s["tried"]), str(s["handled"]), str(s["wrong_repairs"]),
                      str(s["crashes"]), note or "-"))
    widths = [max(len(line[i]) for line in lines) for i in range(len(head))]
    for i, line in enumerate(lines):
        print("  ".join(v.ljust(w) for v, w in zip(line, widths)).rstrip())
        if i == 0:
            print("  ".join("-" * w for w in widths))
    total = {k: sum(s[k] for s in summaries)
             for k in ("tried", "handled", "wrong_repairs", "crashes")}
    print(f"\n{total['handled']} of {total['tried']} trials handled; "
          f"{total['wrong_repairs']} wrong "
          f"repairs, {total['crashes']} agent crashes (goals: 0 and 0); note: what was wrongly "
          f"repaired, the flood's rate reached (goal {FLOOD_GOAL:,})")
    for s in summaries:
        for why in s["why"]:
            print(f"  {s['scenario']}: {why}")
    for failure in failures:
        print(f"run failed: {failure}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=1, help="runs of each scenario (default 1)")
    parser.add_argument("--stalls", type=int, default=10, help="stalls a run (default 10)")
    parser.add_argument("--quick", action="store_true",
                        help="one run a scenario, two stalls each: the matrix in a few minutes")
    parser.add_argument("--scenarios", type=lambda s: [x for x in s.split(",") if x],
                        help="only these (comma separated)")
    parser.add_argument("--json", action="store_true", help="one JSON object per line")
    parser.add_argument("--keep", type=Path, metavar="DIR",
                        help="keep each run's event log and logs in DIR (and, for a foreign "
                             "transmitter, every frame on the bus: bus.asc)")
    parser.add_argument("--child-run", help=argparse.SUPPRESS)
    parser.add_argument("--transmit", help=argparse.SUPPRESS)
    args = parser.parse_args()

    if args.transmit:
        return child_transmit(json.loads(args.transmit))
    if args.child_run:
        from candiag.demo import environment

        environment.end_with_parent()
        return child_run(args.child_run, args.stalls, args.keep)

    names = args.scenarios or [s.name for s in SCENARIOS]
    unknown = [n for n in names if n not in BY_NAME]
    if unknown:
        print(f"error: unknown scenario {', '.join(unknown)}; known scenarios: "
              f"{', '.join(BY_NAME)}", file=sys.stderr)
        return 2
    if args.runs < 1 or args.stalls < 1:
        print("error: --runs and --stalls must be at least 1", file=sys.stderr)
        return 2
    if os.geteuid() != 0 or shutil.which("unshare") is None:
        print("error: needs root and unshare (private network, PID and mount namespaces)",
              file=sys.stderr)
        return 2
    if args.keep:
        args.keep.mkdir(parents=True, exist_ok=True)
    runs, stalls = (1, 2) if args.quick else (args.runs, args.stalls)
    summaries, failures = [], []
    for name in names:
        answers = []
        for i in range(runs):
            keep = ["--keep", str(args.keep.resolve())] if args.keep else []
            answer, err = recovery.in_namespace(
                ["--child-run", name, "--stalls", str(stalls), *keep], RUN_TIMEOUT_S,
                script=Path(__file__))
            if answer is None:
                failures.append(f"{name} run {i + 1}: "
                                f"{err.strip().splitlines()[-1] if err.strip() else '?'}")
                continue
            answers.append(answer)
        summary = summarize(name, answers)
        summaries.append(summary)
        if not args.json:
            print(f"{name}: {summary['handled']}/{summary['tried']} handled, "
                  f"{summary['wrong_repairs']} wrong repairs, {summary['crashes']} crashes",
                  file=sys.stderr)
    if args.json:
        for s in summaries:
            print(json.dumps(s))
        for failure in failures:
            print(json.dumps({"failure": failure}))
    else:
        print_table(summaries, failures)
    return 0 if not failures else 1


if __name__ == "__main__":
    sys.exit(main())
