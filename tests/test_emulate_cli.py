"""``candiag emulate``: as a real subprocess (start, the lines it prints,
SIGINT and SIGTERM, exit codes, control lines answered), and its control
line parsing in-process against emulated nodes on a ``virtual`` bus.

python-can's ``virtual`` bus works inside one process only, so the
subprocess tests cannot talk CAN to the emulated nodes; the in-process
tests do.
"""

from __future__ import annotations

import os
import queue
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path
from typing import IO, Iterator

import can
import pytest

from candiag.cli.emulate import FAULTS, ControlCommand, apply_control, parse_control
from candiag.emulate import NodeSpec, run_nodes
from candiag.model.types import NMTState

ROOT = Path(__file__).resolve().parent.parent
MODEL = ROOT / "models" / "robot.yaml"
DRIVE_EDS = ROOT / "models" / "eds" / "drive.eds"
SONAR_EDS = ROOT / "models" / "eds" / "sonar.eds"
LINE_TIMEOUT_S = 10.0  # generous: a cold interpreter importing canopen on a busy machine


class Emulator:
    """``python -m candiag emulate`` with its output read line by line."""

    def __init__(self, *args: str, stdin: bool = False) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "candiag", "emulate", str(MODEL), *args],
            cwd=ROOT, stdin=subprocess.PIPE if stdin else subprocess.DEVNULL,
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self.out: queue.Queue[str | None] = queue.Queue()
        self.err: queue.Queue[str | None] = queue.Queue()
        self._readers = [threading.Thread(target=self._pump, args=(s, q), daemon=True)
                         for s, q in ((self.proc.stdout, self.out), (self.proc.stderr, self.err))]
        for reader in self._readers:
            reader.start()

    @staticmethod
    def _pump(stream: IO[str] | None, into: queue.Queue[str | None]) -> None:
        assert stream is not None
        for line in stream:
            into.put(line.rstrip("\n"))
        into.put(None)

    def line(self, which: str = "out") -> str | None:
        q = self.out if which == "out" else self.err
        try:
            return q.get(timeout=LINE_TIMEOUT_S)
        except queue.Empty:
            pending = {name: list(other.queue) for name, other in (("out", self.out), ("err", self.err))}
            raise AssertionError(f"no line on std{which} within {LINE_TIMEOUT_S} s; exit "
                                 f"{self.proc.poll()}; unread: {pending}") from None

    def rest(self, which: str = "out") -> list[str]:
        """Every further line until the stream closes."""
        lines = []
        while (line := self.line(which)) is not None:
            lines.append(line)
        return lines

    def send(self, text: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(text + "\n")
        self.proc.stdin.flush()

    def stop(self, sig: int = signal.SIGINT) -> int:
        self.proc.send_signal(sig)
        return self.proc.wait(timeout=LINE_TIMEOUT_S)

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        for stream in (self.proc.stdin, self.proc.stdout, self.proc.stderr):
            if stream is not None:
                stream.close()
        for reader in self._readers:
            reader.join(2.0)


@pytest.fixture
def emulators() -> Iterator[list[Emulator]]:
    started: list[Emulator] = []
    yield started
    for emulator in started:
        emulator.close()


def started_line(name: str, node_id: int, behaviour: str, channel: str = "robot",
                 interface: str = "virtual") -> str:
    return (f"started: node={name} node_id={node_id} bus=can0 interface={interface} "
            f"channel={channel} heartbeat_ms=100 behaviour={behaviour}")


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_runs_every_emulated_node_until_a_signal(emulators: list[Emulator], sig: int) -> None:
    emu = Emulator()
    emulators.append(emu)
    assert emu.line() == started_line("drive", 2, "drive")
    assert emu.line() == started_line("sonar", 3, "sonar")
    time.sleep(0.2)  # running, not just started
    assert emu.proc.poll() is None
    assert emu.stop(sig) == 0
    assert emu.rest() == ["stopping: 2 nodes"]
    assert emu.rest("err") == []


def test_nodes_and_bus_from_the_command_line(emulators: list[Emulator]) -> None:
    emu = Emulator("--nodes", "sonar", "--interface", "virtual", "--channel", "elsewhere")
    emulators.append(emu)
    assert emu.line() == started_line("sonar", 3, "sonar", channel="elsewhere")
    assert emu.stop() == 0
    assert emu.rest() == ["stopping: 1 node"]


def test_unknown_node_is_a_usage_error(emulators: list[Emulator]) -> None:
    emu = Emulator("--nodes", "drive,laser")
    emulators.append(emu)
    assert emu.proc.wait(timeout=LINE_TIMEOUT_S) == 2
    assert emu.rest() == []
    assert emu.rest("err") == ["error: unknown node laser; emulated nodes of robot: drive, sonar"]


def test_control_lines_answered_and_bad_ones_survived(emulators: list[Emulator]) -> None:
    emu = Emulator("--control", "stdin", stdin=True)
    emulators.append(emu)
    assert emu.line().startswith("started: node=drive")  # type: ignore[union-attr]
    assert emu.line().startswith("started: node=sonar")  # type: ignore[union-attr]
    emu.send('{"node": "drive", "fault": "silence", "on": true}')
    assert emu.line() == "applied: node=drive fault=silence on=true"
    emu.send("not json")
    assert emu.line("err") == "error: control line 2: not JSON: Expecting value"
    emu.send('{"node": "sonar", "fault": "babble", "cob_id": "0x183", "rate_hz": 50}')
    assert emu.line() == "applied: node=sonar fault=babble on=true cob_id=0x183 rate_hz=50"
    assert emu.proc.stdin is not None
    emu.proc.stdin.close()  # the end of the control stream does not stop the nodes
    assert emu.line("err") == "control closed: end of stdin"
    time.sleep(0.2)
    assert emu.proc.poll() is None
    assert emu.stop() == 0
    assert emu.rest() == ["stopping: 2 nodes"]


# --------------------------------------------------------------------------
# control lines, in-process
# --------------------------------------------------------------------------
NODES = ("drive", "sonar")


def test_parse_control_defaults_and_arguments() -> None:
    assert parse_control('{"node": "drive", "fault": "silence"}', NODES) == \
        ControlCommand("drive", "silence", True, {})
    cmd = parse_control('{"node": "drive", "fault": "babble", "on": true}', NODES)
    assert dict(cmd.args) == {"rate_hz": 2000.0}  # cob_id: the node's TPDO1, at apply time
    cmd = parse_control('{"node": "drive", "fault": "babble", "cob_id": 386, "rate_hz": 100}', NODES)
    assert dict(cmd.args) == {"cob_id": 0x182, "rate_hz": 100.0}
    cmd = parse_control('{"node": "sonar", "fault": "emcy", "code": "0x4210"}', NODES)
    assert dict(cmd.args) == {"code": 0x4210, "register": 1}
    cmd = parse_control('{"node": "sonar", "fault": "corrupt_pdo", "dlc": 3, "on": false}', NODES)
    assert (cmd.on, dict(cmd.args)) == (False, {"tpdo": 1, "dlc": 3})
    for fault in FAULTS:
        assert parse_control(f'{{"node": "drive", "fault": "{fault}"}}', NODES).fault == fault


@pytest.mark.parametrize("line, message", [
    ("{", "not JSON: Expecting property name enclosed in double quotes"),
    ("[1]", "expected a JSON object, got [1]"),
    ('{"node": "laser", "fault": "silence"}', 'unknown node "laser" (running: drive, sonar)'),
    ('{"fault": "silence"}', "unknown node null (running: drive, sonar)"),
    ('{"node": "drive", "fault": "melt"}', 'unknown fault "melt" (known: silence, mute, stop_heartbeat, '
     'ignore_nmt, babble, preop, stopped, emcy, clear, corrupt_pdo)'),
    ('{"node": "drive", "fault": "silence", "on": 1}', "on must be true or false, got 1"),
    ('{"node": "drive", "fault": "stopped", "on": false}',
     'stopped is an action, not a switch: only "on": true'),
    ('{"node": "drive", "fault": "silence", "rate_hz": 5}',
     "unknown key rate_hz for silence (known: node, fault, on)"),
    ('{"node": "drive", "fault": "babble", "cob_id": "x"}',
     'cob_id must be an integer (or a string like "0x182"), got "x"'),
    ('{"node": "drive", "fault": "babble", "cob_id": true}', "cob_id must be an integer, got true"),
    ('{"node": "drive", "fault": "babble", "rate_hz": 0}', "rate_hz must be a positive number, got 0"),
])
def test_parse_control_errors(line: str, message: str) -> None:
    with pytest.raises(ValueError) as err:
        parse_control(line, NODES)
    assert str(err.value) == message


@pytest.fixture
def nodes() -> Iterator[dict]:
    before = set(threading.enumerate())
    bus = can.Bus(interface="virtual", channel=f"emulate-cli-{uuid.uuid4().hex}")
    network = run_nodes([NodeSpec("drive", 2, DRIVE_EDS, 50, "drive"),
                         NodeSpec("sonar", 3, SONAR_EDS, 50, "sonar")], bus)
    try:
        yield network.nodes
    finally:
        network.stop()
        bus.shutdown()
    deadline = time.monotonic() + 2.0
    while set(threading.enumerate()) - before and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not set(threading.enumerate()) - before, "leaked threads"


def apply(line: str, nodes: dict) -> str:
    return apply_control(parse_control(line, nodes), nodes)


def test_apply_control_pulls_the_switches(nodes: dict) -> None:
    drive, sonar = nodes["drive"], nodes["sonar"]
    assert apply('{"node": "drive", "fault": "silence"}', nodes) == \
        "applied: node=drive fault=silence on=true"
    apply('{"node": "drive", "fault": "mute"}', nodes)
    apply('{"node": "drive", "fault": "stop_heartbeat"}', nodes)
    apply('{"node": "drive", "fault": "ignore_nmt"}', nodes)
    assert apply('{"node": "drive", "fault": "babble", "rate_hz": 10}', nodes) == \
        "applied: node=drive fault=babble on=true rate_hz=10 cob_id=0x182"
    assert apply('{"node": "drive", "fault": "corrupt_pdo", "dlc": 4}', nodes) == \
        "applied: node=drive fault=corrupt_pdo on=true tpdo=1 dlc=4"
    active = drive.faults.active()
    assert {k for k in active} == {"silent", "muted", "heartbeat_off", "ignore_nmt", "babble",
                                        "tpdo1_dlc"}
    assert active["babble"].cob_id == 0x182 and active["tpdo1_dlc"] == 4
    assert apply('{"node": "drive", "fault": "babble", "on": false}', nodes) == \
        "applied: node=drive fault=babble on=false"
    assert apply('{"node": "drive", "fault": "corrupt_pdo", "on": false}', nodes) == \
        "applied: node=drive fault=corrupt_pdo on=false tpdo=1"
    apply('{"node": "drive", "fault": "clear"}', nodes)
    assert drive.faults.active() == {}
    apply('{"node": "sonar", "fault": "stopped"}', nodes)
    assert sonar.state is NMTState.STOPPED
    apply('{"node": "sonar", "fault": "preop"}', nodes)
    assert sonar.state is NMTState.PRE_OPERATIONAL
    assert apply('{"node": "sonar", "fault": "emcy", "code": "0x4210", "register": 9}', nodes) == \
        "applied: node=sonar fault=emcy on=true code=0x4210 register=9"
    assert sonar.get_value(0x1001) == 9
    apply('{"node": "sonar", "fault": "emcy", "on": false}', nodes)
    assert sonar.get_value(0x1001) == 0


def test_apply_control_range_errors_are_value_errors(nodes: dict) -> None:
    with pytest.raises(ValueError, match="COB-ID out of range"):
        apply('{"node": "drive", "fault": "babble", "cob_id": -1}', nodes)
    with pytest.raises(ValueError, match="DLC must be 0..8"):
        apply('{"node": "drive", "fault": "corrupt_pdo", "dlc": 9}', nodes)
