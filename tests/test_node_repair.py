"""Reinitialising CANopen nodes (candiag.bus.nodes).

Pure parts first (abort codes, SDO encoding, read-back comparison), then
round trips against emulated nodes (candiag.emulate) on python-can's
``virtual`` bus: the repairer on one Bus, the emulated nodes on another Bus
of the same channel.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
import uuid
from pathlib import Path
from types import MappingProxyType
from typing import Callable, Iterator

import can
import can.interfaces.virtual
import canopen
import pytest
from canopen import objectdictionary as od

from candiag.bus.nodes import (
    SDO_ABORT_CODES, NodeRepairError, NodeRepairer, NodeRepairReport, NodeStep, Timeouts,
    describe_abort, encode_sdo, heartbeat_period_ms, reinitialise, same_value,
)
from candiag.emulate import NodeSpec, run_nodes
from candiag.errors import AdapterError
from candiag.model.types import Component, Model, NMTState, SdoWrite
from candiag.repair import plan_repair
from candiag.supervisor import Supervisor
from candiag.supervisor.os_effects import RecordingEffects

ROOT = Path(__file__).resolve().parent.parent
DRIVE_EDS = str(ROOT / "models" / "eds" / "drive.eds")
HB_MS = 20  # the emulated drive's stored heartbeat period (short: fast tests)
FAST = Timeouts(boot_s=0.3, sdo_s=0.2, sdo_retries=0, margin_s=0.1)


def wait_until(cond: Callable[[], bool], timeout: float = 1.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.005)
    return cond()


def node_like(robot: Model, name: str = "drive", **params: object) -> Component:
    """The robot's node with some params changed."""
    comp = robot.components[name]
    return dataclasses.replace(comp, params=MappingProxyType({**comp.params, **params}))


def model_with(robot: Model, *nodes: Component) -> Model:
    comps = dict(robot.components)
    comps.update({n.id: n for n in nodes})
    return dataclasses.replace(robot, components=MappingProxyType(comps))


CONFIG = (SdoWrite(0x1017, 0, 50, 2), SdoWrite(0x6040, 0, 0x000F, 2))


# --------------------------------------------------------------------------
# pure
# --------------------------------------------------------------------------
def test_abort_codes_decoded() -> None:
    assert describe_abort(0x06020000) == "0x06020000 object does not exist in the object dictionary"
    assert describe_abort(0x12345678) == "0x12345678 unknown abort code"
    for code in (0x05040000, 0x06010000, 0x06010002, 0x06020000, 0x06040041, 0x06070010,
                 0x06090011, 0x06090030, 0x08000000, 0x08000020, 0x08000022):
        assert code in SDO_ABORT_CODES


def test_encode_sdo_by_size_by_eds_and_errors() -> None:
    eds = canopen.RemoteNode(2, DRIVE_EDS).object_dictionary
    empty = od.ObjectDictionary()
    assert encode_sdo(SdoWrite(0x1017, 0, 100, 2), empty) == b"\x64\x00"
    assert encode_sdo(SdoWrite(0x2000, 1, -2, 4), empty) == b"\xfe\xff\xff\xff"
    assert encode_sdo(SdoWrite(0x2000, 1, 1.5, 4), empty) == b"\x00\x00\xc0\x3f"
    assert encode_sdo(SdoWrite(0x1008, 0, "ab"), empty) == b"ab"
    assert encode_sdo(SdoWrite(0x1008, 0, b"\x01\x02"), empty) == b"\x01\x02"
    assert encode_sdo(SdoWrite(0x1017, 0, 100), eds) == b"\x64\x00"  # UNSIGNED16 in the EDS
    assert encode_sdo(SdoWrite(0x60FF, 0, -1), eds) == b"\xff\xff\xff\xff"  # INTEGER32
    with pytest.raises(ValueError, match="no size given and 0x2100:00 is not in the node's EDS"):
        encode_sdo(SdoWrite(0x2100, 0, 1), eds)
    with pytest.raises(ValueError, match="does not fit in 1 bytes"):
        encode_sdo(SdoWrite(0x2100, 0, 300, 1), empty)


def test_read_back_comparison_and_heartbeat_period(robot: Model) -> None:
    assert same_value(b"\x64\x00", b"\x64\x00")
    assert same_value(b"\x64\x00", b"\x64\x00\x00\x00")  # answered in 4 bytes
    assert not same_value(b"\x64\x00", b"\x65\x00")
    assert not same_value(b"\x64\x00", b"\x64")
    assert heartbeat_period_ms(node_like(robot, heartbeat_ms=100, sdo=())) == 100
    assert heartbeat_period_ms(node_like(robot, heartbeat_ms=100, sdo=CONFIG)) == 50


# --------------------------------------------------------------------------
# on the virtual bus
# --------------------------------------------------------------------------
@pytest.fixture(autouse=True)
def no_leaks() -> Iterator[None]:
    before = set(threading.enumerate())
    channels_before = set(can.interfaces.virtual.channels)
    yield
    assert wait_until(lambda: set(threading.enumerate()) <= before, 2.0), (
        f"leaked threads: {set(threading.enumerate()) - before}")
    assert set(can.interfaces.virtual.channels) <= channels_before, "leaked a virtual channel"


class Rig:
    """Emulated drive (node 2) on one Bus, the repairer's Bus on the same
    channel."""

    def __init__(self) -> None:
        self.channel = channel = f"nodes-{uuid.uuid4().hex}"
        self.emu_bus = can.Bus(interface="virtual", channel=channel)
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.emu = run_nodes([NodeSpec("drive", 2, DRIVE_EDS, HB_MS, "drive")], self.emu_bus)
        self.drive = self.emu["drive"]

    def close(self) -> None:
        self.emu.stop()
        self.bus.shutdown()
        self.emu_bus.shutdown()


@pytest.fixture
def rig() -> Iterator[Rig]:
    r = Rig()
    try:
        yield r
    finally:
        r.close()


@pytest.fixture
def repairer(rig: Rig, robot: Model) -> Iterator[NodeRepairer]:
    model = model_with(robot, node_like(robot, heartbeat_ms=HB_MS, sdo=CONFIG))
    with NodeRepairer(model, "can0", rig.bus, timeouts=FAST) as r:
        yield r


def step_names(report: NodeRepairReport) -> list[str]:
    return [s.name for s in report.steps]


def test_reset_node_restores_values_then_applies_the_configuration(
        rig: Rig, repairer: NodeRepairer) -> None:
    rig.drive.set_value(0x60FF, 0, 1234)   # application value, lost on reset node
    rig.drive.set_value(0x1017, 0, 200)    # a wrong heartbeat period
    report = repairer.reinit("drive")
    assert report.ok, report.describe()
    assert step_names(report) == ["reset", "boot_up", "sdo 0x1017:00", "sdo 0x6040:00", "start",
                                  "operational"]
    assert report.failed_step is None and report.reset == "node"
    assert all(s.duration_s >= 0 for s in report.steps)
    assert report.duration_s >= sum(s.duration_s for s in report.steps) * 0.99
    assert rig.drive.get_value(0x60FF) == 0          # back to the EDS default
    assert rig.drive.get_value(0x1017) == 50         # the model's configuration
    assert rig.drive.get_value(0x6040) == 0x000F
    assert rig.drive.state is NMTState.OPERATIONAL
    assert report.to_json()["steps"][2] == {
        "step": "sdo 0x1017:00", "ok": True, "ms": report.to_json()["steps"][2]["ms"],
        "detail": "wrote and read back 0x3200"}


def test_reset_communication_keeps_application_values(rig: Rig, robot: Model) -> None:
    node = node_like(robot, heartbeat_ms=HB_MS, sdo=CONFIG, reset="communication")
    rig.drive.set_value(0x60FF, 0, 1234)
    report = reinitialise(node, rig.bus, timeouts=FAST)  # on a Bus: a Network just for the call
    assert report.ok, report.describe()
    assert report.reset == "communication"
    assert rig.drive.get_value(0x60FF) == 1234  # outside 0x1000-0x1FFF: kept
    assert rig.drive.get_value(0x1017) == 50
    assert rig.drive.state is NMTState.OPERATIONAL


def test_muted_node_is_cured_by_its_reset(rig: Rig, repairer: NodeRepairer) -> None:
    rig.drive.faults.mute()  # a wedged transmit path: hears NMT, sends nothing
    report = repairer.reinit("drive")
    assert report.ok, report.describe()
    assert not rig.drive.faults.muted


def test_node_that_ignores_nmt_fails_at_boot_up(rig: Rig, repairer: NodeRepairer) -> None:
    rig.drive.faults.ignore_nmt()
    report = repairer.reinit(2)  # by node id
    assert not report.ok
    assert step_names(report) == ["reset", "boot_up"]
    failed = report.failed_step
    assert failed is not None and failed.step is NodeStep.BOOT_UP
    assert failed.detail.startswith("no boot-up within 300 ms; heartbeats kept coming in state "
                                    "pre_operational")
    assert 0.25 < failed.duration_s < 0.6
    assert "failed at boot_up" in report.describe()
    assert report.to_json()["failed_step"] == "boot_up"


def test_silent_node_fails_at_boot_up(rig: Rig, repairer: NodeRepairer) -> None:
    rig.drive.faults.silence()
    report = repairer.reinit("drive")
    assert report.failed_step is not None and report.failed_step.step is NodeStep.BOOT_UP
    assert report.failed_step.detail == "no boot-up within 300 ms; nothing heard from the node"


def test_no_operational_heartbeat_fails_the_last_step(rig: Rig, repairer: NodeRepairer) -> None:
    rig.drive.faults.stop_heartbeat()  # the boot-up still comes, heartbeats do not
    report = repairer.reinit("drive")
    assert step_names(report)[-1] == "operational"
    failed = report.failed_step
    assert failed is not None and failed.step is NodeStep.OPERATIONAL
    # 3 x the configured 50 ms + the 100 ms margin
    assert failed.detail.startswith("no operational heartbeat within 250 ms")
    assert rig.drive.state is NMTState.OPERATIONAL  # it did start; it is just not heard


@pytest.mark.parametrize("write, code", [
    (SdoWrite(0x2100, 0, 5, 4), 0x06020000),   # no such object
    (SdoWrite(0x1000, 0, 5, 4), 0x06010002),   # read-only
    (SdoWrite(0x1018, 9, 5, 4), 0x06090011),   # no such subindex
])
def test_sdo_abort_is_decoded_and_stops_the_sequence(rig: Rig, robot: Model, write: SdoWrite,
                                                     code: int) -> None:
    node = node_like(robot, heartbeat_ms=HB_MS, sdo=(CONFIG[0], write, CONFIG[1]))
    with NodeRepairer(model_with(robot, node), "can0", rig.bus, timeouts=FAST) as repairer:
        report = repairer.reinit("drive")
    failed = report.failed_step
    assert failed is not None and failed.step is NodeStep.SDO
    assert (failed.index, failed.subindex, failed.abort_code) == (write.index, write.subindex, code)
    assert failed.detail == f"download aborted by the node: {describe_abort(code)}"
    assert step_names(report)[-1] == failed.name  # no NMT start after a failed configuration
    assert report.to_json()["steps"][-1]["abort"] == SDO_ABORT_CODES[code]
    assert rig.drive.state is NMTState.PRE_OPERATIONAL


def test_sdo_timeout_is_reported_with_the_client_abort(rig: Rig, robot: Model,
                                                       caplog: pytest.LogCaptureFixture) -> None:
    node = node_like(robot, heartbeat_ms=HB_MS, sdo=CONFIG)
    rig.drive.local_node.sdo.on_request = lambda *args: None  # boots, never answers SDO
    timeouts = dataclasses.replace(FAST, sdo_s=0.1, sdo_retries=1)
    with caplog.at_level(logging.CRITICAL, logger="canopen"):
        with NodeRepairer(model_with(robot, node), "can0", rig.bus, timeouts=timeouts) as repairer:
            report = repairer.reinit("drive")
    failed = report.failed_step
    assert failed is not None and failed.name == "sdo 0x1017:00", report.describe()
    assert failed.abort_code == 0x05040000
    assert "download: no SDO response within 100 ms (2 attempts)" in failed.detail
    assert 0.18 < failed.duration_s < 0.5


def test_heartbeat_hook_called_before_the_reset(rig: Rig, robot: Model) -> None:
    calls: list[tuple[str, float, float, NMTState]] = []
    node = node_like(robot, heartbeat_ms=HB_MS, sdo=CONFIG)

    def hook(name: str, until: float) -> None:
        calls.append((name, time.monotonic(), until, rig.drive.state))

    rig.drive.fall_to(NMTState.OPERATIONAL)  # a reset sent before the hook would show pre-op
    with NodeRepairer(model_with(robot, node), "can0", rig.bus, timeouts=FAST,
                      expect_bootup=hook) as repairer:
        assert repairer.heartbeat_hook is hook
        report = repairer.reinit("drive")
    assert report.ok
    [(name, at, until, state)] = calls
    assert (name, state) == ("drive", NMTState.OPERATIONAL)  # called before the reset
    assert until - at == pytest.approx(FAST.boot_s + 3 * 0.050 + FAST.margin_s, abs=0.02)


def test_supervisor_runs_reinit_steps_through_the_repairer(
        rig: Rig, repairer: NodeRepairer, tmp_path: Path) -> None:
    plan = plan_repair(repairer.model, ["drive"])
    assert [(s.action.value, s.component) for s in plan.steps] == [("reinit", "drive")]
    sup = Supervisor(repairer.model, tmp_path, RecordingEffects(),
                     executors={"reinit": repairer.execute})
    result = sup.execute(plan)
    assert result.ok and isinstance(result.steps[0].result, NodeRepairReport)
    rig.drive.faults.silence()
    result = sup.execute(plan)
    assert not result.ok and "failed at boot_up" in (result.steps[0].error or "")
    with pytest.raises(NodeRepairError) as err:
        repairer.execute(plan.steps[0])
    assert err.value.report.failed_step is not None


def test_unknown_node_and_closed_repairer(rig: Rig, repairer: NodeRepairer) -> None:
    with pytest.raises(AdapterError, match=r"no CANopen node 9 on bus can0 \(known: drive \(2\), "
                                           r"sonar \(3\)\)"):
        repairer.reinit(9)
    repairer.close()
    with pytest.raises(AdapterError, match="closed"):
        repairer.reinit("drive")


class FlakyBus(can.BusABC):
    """A virtual Bus whose next recv fails once when told (an interface
    taken down under the reader)."""

    def __init__(self, channel: str) -> None:
        super().__init__(channel=channel)
        self.inner = can.Bus(interface="virtual", channel=channel)
        self.channel_info = f"flaky {channel}"
        self.fail = threading.Event()

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self.fail.is_set():
            self.fail.clear()
            raise can.CanOperationError("Network is down", error_code=100)
        return self.inner.recv(timeout), False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.inner.send(msg, timeout)

    def shutdown(self) -> None:
        super().shutdown()
        self.inner.shutdown()


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")
def test_dead_reader_is_restarted(rig: Rig, robot: Model, caplog: pytest.LogCaptureFixture) -> None:
    bus = FlakyBus(rig.channel)
    try:
        model = model_with(robot, node_like(robot, heartbeat_ms=HB_MS, sdo=CONFIG))
        with NodeRepairer(model, "can0", bus, timeouts=FAST) as repairer:
            bus.fail.set()
            assert wait_until(lambda: repairer.network.notifier.exception is not None)
            with caplog.at_level(logging.WARNING, logger="candiag.bus.nodes"):
                report = repairer.reinit("drive")
            assert report.ok, report.describe()
            assert "reader restarted: bus=can0 error=Network is down" in caplog.text
    finally:
        bus.shutdown()


def test_round_trip_time(rig: Rig, robot: Model, capsys: pytest.CaptureFixture[str]) -> None:
    """The figure for the report: a reinitialisation with the robot model's
    own settings (heartbeat 100 ms, one SDO write) on the virtual bus."""
    rig.drive.set_value(0x1017, 0, 100)
    node = robot.components["drive"]
    with NodeRepairer(robot, "can0", rig.bus) as repairer:
        times = [repairer.reinit(node).duration_s for _ in range(3)]
    with capsys.disabled():
        print(f"\nreinit round trip (robot drive, virtual bus): "
              + ", ".join(f"{t * 1e3:.1f} ms" for t in times))
    assert max(times) < 0.5  # the operational heartbeat comes within one 100 ms period
