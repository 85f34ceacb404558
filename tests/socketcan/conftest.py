"""The socketcan tier: tests over real SocketCAN on a vcan interface.

Every test under tests/socketcan/ is marked ``socketcan``. They run where a
python-can ``socketcan`` Bus opens on vcan0 (or on $CANDIAG_VCAN) and the
interface is up: a kernel with vcan after ./vcan_setup.sh, or the project's VM
(tools/vmtest/run.py, which sets CANDIAG_VM=1 and creates vcan0). Elsewhere
they are skipped with one line that says why and how to get them run. Inside
the VM nothing in this tier may skip: what would be a skip on the host fails
there, so a VM run cannot pass without having run the tier.

Timings: the guest is a software-emulated CPU, many times slower than the
host. Tests multiply every timeout by ``CANDIAG_TIME_SCALE`` (1 on the host;
the VM runner measures the guest at each run and sets it: tools/vmtest/calibrate.py) through the ``timeout`` fixture, one factor for all;
``eventually`` polls a condition within such a scaled bound, and ``robot_on``
gives models/robot.yaml on a socketcan channel, its observer windows optionally
stretched by the same factor (``scaled_model``).
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
from pathlib import Path
from typing import Callable, Iterator

import pytest

HERE = Path(__file__).resolve().parent
CHANNEL = os.environ.get("CANDIAG_VCAN", "vcan0")
IN_VM = os.environ.get("CANDIAG_VM") == "1"
TIME_SCALE = float(os.environ.get("CANDIAG_TIME_SCALE", "1"))
#: How much slower than the host the VM runner measured the guest (None: not measured)
GUEST_FACTOR = (float(os.environ["CANDIAG_GUEST_FACTOR"])
                if os.environ.get("CANDIAG_GUEST_FACTOR") else None)
#: A vcan interface of the tests' own, for taking down and removing: never vcan0,
#: which other programs on a developer's machine may be using.
SCRATCH_IFACE = "vcan-candiag"
IFF_UP = 0x1

HOW_TO = ("run ./vcan_setup.sh on a kernel with vcan, or `make test-socketcan` to run this "
          "tier in the project's VM (needs qemu-system-x86)")


def unavailable(reason: str) -> None:
    """Skip the test on the host; fail it in the VM, where everything must be there."""
    if IN_VM:
        pytest.fail(f"in the VM: {reason}", pytrace=False)
    pytest.skip(reason)


def _why_unusable(channel: str) -> str | None:
    """None when a python-can socketcan Bus opens on ``channel`` and it is up; else why not."""
    if not hasattr(socket, "AF_CAN"):
        return "this Python has no AF_CAN"
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except OSError as exc:
        return f"no SocketCAN in kernel {os.uname().release}: {exc.strerror}"
    import can

    try:
        bus = can.Bus(interface="socketcan", channel=channel)
    except (OSError, can.CanError) as exc:
        return f"a socketcan Bus does not open on {channel}: {exc}"
    bus.shutdown()
    try:
        flags = int(Path(f"/sys/class/net/{channel}/flags").read_text(), 16)
    except (OSError, ValueError):
        return None  # opened; no sysfs to ask
    if not flags & IFF_UP:
        return f"{channel} is down (ip link set {channel} up)"
    return None


_WHY = _why_unusable(CHANNEL)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if item.path.is_relative_to(HERE):
            item.add_marker(pytest.mark.socketcan)


def pytest_report_header(config: pytest.Config) -> str:
    where = "in the project's VM" if IN_VM else "on the host"
    state = "usable" if _WHY is None else f"not usable ({_WHY})"
    measured = f" (guest measured {GUEST_FACTOR:g}x slower)" if GUEST_FACTOR is not None else ""
    return (f"socketcan tier: {CHANNEL} {state}, {where}, CANDIAG_TIME_SCALE={TIME_SCALE:g}"
            + measured)


SKIP_REASON = f"no usable {CHANNEL} ({_WHY}): {HOW_TO}"


@pytest.fixture(autouse=True)
def _vcan_available() -> None:
    if _WHY is not None:
        unavailable(SKIP_REASON)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo):
    # All the tier's "no vcan0" skips point here, so that -rs shows them as one line.
    outcome = yield
    report = outcome.get_result()
    if (_WHY is not None and report.skipped and isinstance(report.longrepr, tuple)
            and item.path.is_relative_to(HERE) and report.longrepr[2].endswith(SKIP_REASON)):
        report.longrepr = (str(Path(__file__)), None, report.longrepr[2])


@pytest.fixture(scope="session")
def channel() -> str:
    return CHANNEL


@pytest.fixture(scope="session")
def timeout() -> Callable[[float], float]:
    """``timeout(seconds)``: seconds scaled by CANDIAG_TIME_SCALE."""
    return lambda seconds: seconds * TIME_SCALE


@pytest.fixture
def make_bus(channel: str) -> Iterator[Callable[..., object]]:
    """``make_bus(**kwargs)``: a python-can socketcan Bus, shut down after the test."""
    import can

    buses: list[can.BusABC] = []

    def make(iface: str | None = None, **kwargs) -> can.BusABC:
        bus = can.Bus(interface="socketcan", channel=iface or channel, **kwargs)
        buses.append(bus)
        return bus

    yield make
    for bus in buses:
        bus.shutdown()


def _ip(*args: str) -> subprocess.CompletedProcess[str]:
    ip_cmd = shutil.which("ip")
    if ip_cmd is None:
        unavailable("the `ip` command is missing: install iproute2")
    return subprocess.run([ip_cmd, *args], capture_output=True, text=True, timeout=30,
                          check=False)


@pytest.fixture(scope="session")
def ip() -> Callable[..., subprocess.CompletedProcess[str]]:
    """``ip(*args)``: iproute2's ip, run with an argv list (output captured, not checked)."""
    return _ip


@pytest.fixture
def scratch_iface(ip) -> Iterator[str]:
    """A fresh vcan interface of the test's own (created up, removed afterwards)."""
    if os.geteuid() != 0:
        unavailable(f"creating {SCRATCH_IFACE} needs root (CAP_NET_ADMIN)")
    ip("link", "del", "dev", SCRATCH_IFACE)  # a leftover of an interrupted run
    made = ip("link", "add", "dev", SCRATCH_IFACE, "type", "vcan")
    if made.returncode != 0:
        unavailable(f"ip link add dev {SCRATCH_IFACE} type vcan: {made.stderr.strip()}")
    try:
        up = ip("link", "set", SCRATCH_IFACE, "up")
        assert up.returncode == 0, up.stderr
        yield SCRATCH_IFACE
    finally:
        ip("link", "del", "dev", SCRATCH_IFACE)


# -- the robot model on a vcan interface -------------------------------------------------------

#: Observer parameters that are time windows (ms) bounding how LATE something may
#: be: what ``scaled_model`` stretches (multiplies).
WINDOW_KEYS = ("max_gap_ms", "within_ms", "consumer_ms", "answer_within_ms", "silent_ms",
               "stale_ms")
#: ... and the ones bounding how FAST a producer may be (a babbler): these it
#: divides. The producers (services, emulated nodes, the kernel's broadcast
#: manager) keep their real-time periods in the guest, but a starved reader takes
#: queued frames in bursts, whose gaps look short.
MIN_GAP_KEYS = ("min_gap_ms",)


def on_bus(model, interface: str, channel: str):
    """``model`` with every bus component set to python-can ``interface``/``channel``
    (dataclasses.replace of the params, as candiag.demo.robot.demo_model does)."""
    from dataclasses import replace
    from types import MappingProxyType

    from candiag.model.types import Kind

    components = {
        cid: replace(comp, params=MappingProxyType({**comp.params, "interface": interface,
                                                     "channel": channel}))
        if comp.kind is Kind.BUS else comp
        for cid, comp in model.components.items()}
    return replace(model, components=MappingProxyType(components))


def without_observers(model, *observer_ids: str):
    from dataclasses import replace
    from types import MappingProxyType

    missing = set(observer_ids) - set(model.observers)
    assert not missing, f"no such observers: {missing}"
    return replace(model, observers=MappingProxyType(
        {oid: spec for oid, spec in model.observers.items() if oid not in observer_ids}))


def scaled_model(model, factor: float):
    """``model`` with every observer's tolerance widened by ``factor``: the time
    windows (WINDOW_KEYS) and the model's own ``settle_ms``, if it has one,
    multiplied, the minimum gaps (MIN_GAP_KEYS) divided. The heartbeat observers'
    ``consumer_ms`` is already derived from the nodes' heartbeat period at load time
    (3 x heartbeat_ms), so it is scaled here with the rest; the nodes' own heartbeat
    period (what they are configured to send) is not. The agent derives its settle,
    grace and verify times from the windows: they follow."""
    from dataclasses import replace
    from types import MappingProxyType

    if factor == 1:
        return model
    observers = {}
    for oid, spec in model.observers.items():
        params = dict(spec.params)
        for key, value in spec.params.items():
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                continue
            if key in WINDOW_KEYS:
                params[key] = value * factor
            elif key in MIN_GAP_KEYS:
                params[key] = value / factor
        observers[oid] = replace(spec, params=MappingProxyType(params))
    settle = model.settle_ms * factor if model.settle_ms is not None else None
    return replace(model, observers=MappingProxyType(observers), settle_ms=settle)


@pytest.fixture(scope="session")
def robot_on(robot) -> Callable[..., object]:
    """``robot_on(channel, without=(), scale=1)``: models/robot.yaml with its bus on
    socketcan ``channel``, some observers left out, the windows scaled."""

    def make(channel: str, without: tuple[str, ...] = (), scale: float = 1):
        return scaled_model(without_observers(on_bus(robot, "socketcan", channel), *without),
                            scale)

    return make


@pytest.fixture(scope="session")
def eventually(timeout) -> Callable[..., None]:
    """``eventually(cond, seconds, what)``: poll ``cond`` until true within
    ``timeout(seconds)``; fail with ``what`` (a string or a callable giving one)."""
    import time

    def wait(cond: Callable[[], object], seconds: float, what: object = "condition",
             poll_s: float = 0.01) -> None:
        deadline = time.monotonic() + timeout(seconds)
        while not cond():
            if time.monotonic() > deadline:
                text = what() if callable(what) else what
                pytest.fail(f"not within {timeout(seconds):g} s: {text}", pytrace=False)
            time.sleep(poll_s)

    return wait
