"""Bus restarts (candiag.bus.restart): the iproute2 commands with a
recording fake runner (exact argv), and a reopen of a live FrameSource on
python-can's ``virtual`` bus. The real socketcan path runs in the VM tier.
"""

from __future__ import annotations

import dataclasses
import subprocess
import threading
import time
import uuid
from types import MappingProxyType
from typing import Any, Callable, Iterator

import can
import can.interfaces.virtual
import pytest

from candiag.bus.restart import restart_bus
from candiag.bus.source import FrameSource
from candiag.errors import AdapterError
from candiag.model.types import Component, Model
from candiag.observers import build_observers
from candiag.observers.frames import FrameRouter

CAP_MESSAGE = ("restart of can0 needs CAP_NET_ADMIN: run candiag as root or give it the "
               "capability (see the unit file)")


def bus_like(robot: Model, **params: object) -> Component:
    comp = robot.components["can0"]
    return dataclasses.replace(comp, params=MappingProxyType({**comp.params, **params}))


def socketcan(robot: Model, **params: object) -> Component:
    return bus_like(robot, interface="socketcan", channel="can0", **params)


class FakeRunner:
    """Records every argv; answers from ``script`` (argv prefix -> (exit,
    stdout, stderr) or an exception), else exit 0."""

    def __init__(self, script: dict[tuple[str, ...], Any] | None = None) -> None:
        self.calls: list[list[str]] = []
        self.kwargs: list[dict] = []
        self.script = script or {}

    def __call__(self, argv: list[str], **kwargs: Any) -> subprocess.CompletedProcess[str]:
        assert isinstance(argv, list) and "shell" not in kwargs
        self.calls.append(list(argv))
        self.kwargs.append(kwargs)
        answer = self.script.get(tuple(argv), (0, "", ""))
        if isinstance(answer, BaseException):
            raise answer
        code, out, err = answer
        return subprocess.CompletedProcess(argv, code, out, err)


class FakeSource:
    def __init__(self, reopens: bool = True) -> None:
        self.bus: object | None = object()
        self.reopened = 0
        self._reopens = reopens

    def reopen(self) -> None:
        self.reopened += 1
        self.bus = object() if self._reopens else None


DOWN = ["ip", "link", "set", "can0", "down"]
UP = ["ip", "link", "set", "can0", "up"]
SHOW = ["ip", "-details", "-json", "link", "show", "dev", "can0"]
RESTART_MS = ["ip", "link", "set", "can0", "type", "can", "restart-ms", "100"]


def link_json(kind: str) -> tuple[int, str, str]:
    return 0, f'[{{"ifname": "can0", "linkinfo": {{"info_kind": "{kind}"}}}}]', ""


def test_socketcan_down_up_then_reopen(robot: Model) -> None:
    runner, source = FakeRunner(), FakeSource()
    report = restart_bus(socketcan(robot), source, runner=runner)
    assert report.ok and report.error is None
    assert runner.calls == [DOWN, UP]
    assert all(k["check"] is False and k["capture_output"] and k["timeout"] == 5.0
               for k in runner.kwargs)
    assert [s.name for s in report.steps] == ["link down", "link up", "reopen"]
    assert source.reopened == 1
    assert report.to_json()["steps"][0] == {"step": "link down", "ok": True,
                                            "ms": report.to_json()["steps"][0]["ms"], "argv": DOWN}


def test_restart_ms_set_on_a_real_can_interface(robot: Model) -> None:
    runner = FakeRunner({tuple(SHOW): link_json("can")})
    report = restart_bus(socketcan(robot, restart_ms=100), FakeSource(), runner=runner)
    assert report.ok
    assert runner.calls == [SHOW, DOWN, RESTART_MS, UP]


def test_restart_ms_not_set_on_vcan(robot: Model) -> None:
    runner = FakeRunner({tuple(SHOW): link_json("vcan")})
    report = restart_bus(socketcan(robot, restart_ms=100), FakeSource(), runner=runner)
    assert report.ok
    assert runner.calls == [SHOW, DOWN, UP]
    step = next(s for s in report.steps if s.name == "restart-ms")
    assert step.detail == "not set: can0 is a vcan, not a CAN controller"


def test_without_cap_net_admin_a_clear_failed_report(robot: Model) -> None:
    runner = FakeRunner({tuple(DOWN): (2, "", "RTNETLINK answers: Operation not permitted\n")})
    source = FakeSource()
    report = restart_bus(socketcan(robot), source, runner=runner)
    assert not report.ok
    assert report.error == CAP_MESSAGE
    assert report.describe() == CAP_MESSAGE
    assert runner.calls == [DOWN]  # nothing was taken down, so nothing to bring up
    assert report.failed_step is not None and report.failed_step.detail == (
        "exit 2: RTNETLINK answers: Operation not permitted")
    assert source.reopened == 0
    assert report.to_json()["failed_step"] == "link down"


def test_channel_named_when_it_differs_from_the_bus(robot: Model) -> None:
    down = ["ip", "link", "set", "vcan0", "down"]
    runner = FakeRunner({tuple(down): (2, "", "RTNETLINK answers: Operation not permitted")})
    report = restart_bus(bus_like(robot, interface="socketcan", channel="vcan0"), runner=runner)
    assert report.error == ("restart of can0 (interface vcan0) needs CAP_NET_ADMIN: run candiag as "
                            "root or give it the capability (see the unit file)")


def test_interface_brought_up_even_after_a_failed_step(robot: Model) -> None:
    runner = FakeRunner({tuple(SHOW): link_json("can"),
                         tuple(RESTART_MS): (2, "", "RTNETLINK answers: Device or resource busy")})
    source = FakeSource()
    report = restart_bus(socketcan(robot, restart_ms=100), source, runner=runner)
    assert runner.calls == [SHOW, DOWN, RESTART_MS, UP]
    assert not report.ok
    assert report.error == ("restart of can0 failed: ip link set can0 type can restart-ms 100: "
                            "RTNETLINK answers: Device or resource busy")
    assert source.reopened == 0


@pytest.mark.parametrize("exc, text", [
    (FileNotFoundError(2, "No such file or directory: 'ip'"), "ip not found (install iproute2)"),
    (subprocess.TimeoutExpired(DOWN, 5.0), "cannot run ip link set can0 down: Command"),
])
def test_missing_ip_or_hung_command(robot: Model, exc: BaseException, text: str) -> None:
    report = restart_bus(socketcan(robot), runner=FakeRunner({tuple(DOWN): exc}))
    assert not report.ok and report.failed_step is not None
    assert report.failed_step.detail.startswith(text)


def test_bus_that_does_not_reopen(robot: Model) -> None:
    source = FakeSource(reopens=False)
    report = restart_bus(robot.components["can0"], source, runner=FakeRunner(),
                         reopen_timeout_s=0.05)
    assert not report.ok
    assert report.error == "restart of can0 (interface robot) failed: the bus is not open again within 50 ms"


def test_virtual_without_source_runs_nothing(robot: Model) -> None:
    runner = FakeRunner()
    report = restart_bus(robot.components["can0"], runner=runner)
    assert report.ok and runner.calls == []
    assert report.steps[0].detail == "no frame source: nothing to reopen"


def test_not_a_bus(robot: Model) -> None:
    with pytest.raises(AdapterError, match="drive is a canopen_node, not a bus"):
        restart_bus(robot.components["drive"])


# --------------------------------------------------------------------------
# a live FrameSource on the virtual bus
# --------------------------------------------------------------------------
@pytest.fixture(autouse=True)
def no_leaks() -> Iterator[None]:
    before = set(threading.enumerate())
    channels_before = set(can.interfaces.virtual.channels)
    yield
    assert wait_until(lambda: set(threading.enumerate()) <= before, 2.0), (
        f"leaked threads: {set(threading.enumerate()) - before}")
    assert set(can.interfaces.virtual.channels) <= channels_before, "leaked a virtual channel"


def wait_until(cond: Callable[[], bool], timeout: float = 1.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.005)
    return cond()


def test_virtual_bus_reopened_under_a_live_frame_source(robot: Model) -> None:
    channel = f"restart-{uuid.uuid4().hex}"
    router = FrameRouter(robot, "can0", build_observers(robot))
    source = FrameSource(robot, "can0", router, threading.Lock(),
                         factory=lambda **kw: can.Bus(**{**kw, "channel": channel}))
    sender = can.Bus(interface="virtual", channel=channel)
    runner = FakeRunner()
    try:
        source.start()
        assert wait_until(lambda: source.bus is not None)
        sync = can.Message(arbitration_id=0x080, data=b"", is_extended_id=False)
        sender.send(sync)
        assert wait_until(lambda: router.stats.frames == 1)
        old = source.bus
        report = restart_bus(robot.components["can0"], source, runner=runner)
        assert report.ok, report.describe()
        assert runner.calls == []  # no interface to take down
        assert source.bus is not None and source.bus is not old
        sender.send(sync)
        assert wait_until(lambda: router.stats.frames == 2)
    finally:
        source.stop()
        sender.shutdown()


# -- the controller as the kernel has it -----------------------------------------------
def test_the_kernels_controller_state_and_counters_are_read_from_ip() -> None:
    import json
    from pathlib import Path

    from candiag.bus.linkstate import link_state, parse_link_state

    sample = json.loads((Path(__file__).parent / "data" / "ip-link-can0-busoff.json").read_text())
    assert parse_link_state(sample[0]) == {
        "state": "bus-off", "tec": 248, "rec": 0, "restart_ms": 100,
        "counts": {"error_warning": 4, "error_passive": 4, "bus_off": 3, "restarts": 3,
                   "bus_error": 1520, "arbitration_lost": 0}}
    # the real ip: loopback has no CAN controller, a missing interface no entry
    assert link_state("lo") is None
    assert link_state("nosuchcan9") is None
    assert parse_link_state(None) is None and parse_link_state({"linkinfo": {"info_kind": "vcan"}}) is None
