"""Restarting a bus: the repair of a ``bus`` component (DESIGN.md, "Repair").

For socketcan the interface is taken down and up again with iproute2, and
on a real CAN interface (not vcan) the model's ``restart_ms`` (automatic
restart after bus-off) is set while it is down::

    ip link set CH down
    ip link set CH type can restart-ms N     # restart_ms set, kind "can" only
    ip link set CH up

The kind is asked only when ``restart_ms`` is set
(``ip -details -json link show dev CH``). Then, on every interface, the
python-can Bus is closed and reopened through the frame source's
``reopen()`` (its reader opens it again), and the restart waits until it is
open. Commands are argv lists run by an injected ``runner``
(``subprocess.run`` by default; tests pass a recording fake), never through
a shell. A missing CAP_NET_ADMIN, a missing ``ip`` or a failed command
gives a failed :class:`BusRestartReport`, not an exception; an interface
taken down is always brought up again, even after a failed step.
"""

from __future__ import annotations

import logging
import subprocess
import time
from dataclasses import dataclass
from typing import Any, Callable, Protocol, Sequence

import can

from ..errors import AdapterError
from ..model.types import Component, Kind
from .linkstate import ip_link

logger = logging.getLogger(__name__)

Runner = Callable[..., "subprocess.CompletedProcess[str]"]
Clock = Callable[[], float]

#: What iproute2 prints when the capability is missing.
EPERM_TEXT = "Operation not permitted"


class Reopenable(Protocol):
    """What a restart needs of a frame source
    (:class:`~candiag.bus.source.FrameSource`)."""

    bus: can.BusABC | None

    def reopen(self) -> None: ...


@dataclass(frozen=True)
class RestartStep:
    """One step: ``link down``, ``restart-ms``, ``link up`` (with the argv
    run) or ``reopen``."""

    name: str
    ok: bool
    duration_s: float
    argv: tuple[str, ...] | None = None
    detail: str = ""

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"step": self.name, "ok": self.ok, "ms": round(self.duration_s * 1e3, 3)}
        if self.argv is not None:
            out["argv"] = list(self.argv)
        if self.detail:
            out["detail"] = self.detail
        return out


@dataclass(frozen=True)
class BusRestartReport:
    """What a restart did. ``error`` is the one line for the operator
    (None when it worked)."""

    bus: str
    interface: str
    channel: str
    steps: tuple[RestartStep, ...]
    duration_s: float
    error: str | None = None

    @property
    def ok(self) -> bool:
        return self.error is None

    @property
    def failed_step(self) -> RestartStep | None:
        return next((s for s in self.steps if not s.ok), None)

    def describe(self) -> str:
        if self.ok:
            return f"restart of {self.bus} done in {self.duration_s * 1e3:.0f} ms"
        return self.error or f"restart of {self.bus} failed"

    def to_json(self) -> dict[str, Any]:
        failed = self.failed_step
        return {"bus": self.bus, "interface": self.interface, "channel": self.channel, "ok": self.ok,
                "error": self.error, "failed_step": failed.name if failed else None,
                "ms": round(self.duration_s * 1e3, 3), "steps": [s.to_json() for s in self.steps]}


class _Restart:
    def __init__(self, component: Component, source: Reopenable | None, runner: Runner,
                 clock: Clock, sleep: Callable[[float], None], command_timeout_s: float,
                 reopen_timeout_s: float) -> None:
        self.component = component
        self.source = source
        self.runner = runner
        self.clock = clock
        self.sleep = sleep
        self.command_timeout_s = command_timeout_s
        self.reopen_timeout_s = reopen_timeout_s
        self.interface = str(component.params.get("interface"))
        self.channel = str(component.params.get("channel"))
        self.steps: list[RestartStep] = []
        self.error: str | None = None

    @property
    def name(self) -> str:
        bus = self.component.id
        return bus if bus == self.channel else f"{bus} (interface {self.channel})"

    def _fail(self, error: str) -> None:
        if self.error is None:
            self.error = error

    def run(self) -> BusRestartReport:
        t0 = self.clock()
        logger.info("bus restart started: bus=%s interface=%s channel=%s", self.component.id,
                    self.interface, self.channel)
        if self.interface == "socketcan":
            self._link()
        if self.error is None:
            self._reopen()
        report = BusRestartReport(self.component.id, self.interface, self.channel,
                                  tuple(self.steps), self.clock() - t0, self.error)
        if report.ok:
            logger.info("bus restart done: bus=%s ms=%.0f", self.component.id, report.duration_s * 1e3)
        else:
            logger.error("bus restart failed: bus=%s ms=%.0f reason=%s", self.component.id,
                         report.duration_s * 1e3, report.error)
        return report

    # -- iproute2 ---------------------------------------------------------------
    def _command(self, name: str, argv: Sequence[str]) -> bool:
        began = self.clock()
        argv = tuple(argv)
        try:
            proc = self.runner(list(argv), capture_output=True, text=True,
                               timeout=self.command_timeout_s, check=False)
        except FileNotFoundError:
            detail = f"{argv[0]} not found (install iproute2)"
            self._fail(f"restart of {self.name} failed: {detail}")
        except (OSError, subprocess.SubprocessError) as exc:
            detail = f"cannot run {' '.join(argv)}: {exc}"
            self._fail(f"restart of {self.name} failed: {detail}")
        else:
            if proc.returncode == 0:
                self.steps.append(RestartStep(name, True, self.clock() - began, argv))
                return True
            text = " ".join((proc.stderr or proc.stdout or "").split()) or "no output"
            detail = f"exit {proc.returncode}: {text}"
            if EPERM_TEXT in text:
                self._fail(f"restart of {self.name} needs CAP_NET_ADMIN: run candiag as root or "
                           f"give it the capability (see the unit file)")
            else:
                self._fail(f"restart of {self.name} failed: {' '.join(argv)}: {text}")
        self.steps.append(RestartStep(name, False, self.clock() - began, argv, detail))
        return False

    def _kind(self) -> str | None:
        """``can``, ``vcan``, ... from ``ip -details -json link show``; None
        if it cannot be told."""
        link = ip_link(self.channel, self.runner, self.command_timeout_s)
        kind = ((link or {}).get("linkinfo") or {}).get("info_kind")
        return str(kind) if kind is not None else None

    def _link(self) -> None:
        ch = self.channel
        restart_ms = self.component.params.get("restart_ms")
        kind = self._kind() if restart_ms is not None else None
        if not self._command("link down", ["ip", "link", "set", ch, "down"]):
            return
        if restart_ms is not None:
            if kind == "can":
                self._command("restart-ms",
                              ["ip", "link", "set", ch, "type", "can", "restart-ms", str(int(restart_ms))])
            else:
                self.steps.append(RestartStep(
                    "restart-ms", True, 0.0, None,
                    f"not set: {ch} is {'a ' + kind if kind else 'of unknown kind'}, "
                    f"not a CAN controller"))
        self._command("link up", ["ip", "link", "set", ch, "up"])  # even after a failed step

    # -- the Bus ---------------------------------------------------------------
    def _reopen(self) -> None:
        began = self.clock()
        source = self.source
        if source is None:
            self.steps.append(RestartStep("reopen", True, 0.0, None, "no frame source: nothing to reopen"))
            return
        try:
            source.reopen()
        except Exception as exc:  # noqa: BLE001 - a vendor error closing the Bus
            self.steps.append(RestartStep("reopen", False, self.clock() - began, None, str(exc)))
            self._fail(f"restart of {self.name} failed: cannot close the bus: {exc}")
            return
        deadline = time.monotonic() + self.reopen_timeout_s
        while source.bus is None and time.monotonic() < deadline:
            self.sleep(0.01)
        if source.bus is None:
            detail = f"not open again within {self.reopen_timeout_s * 1e3:.0f} ms"
            self.steps.append(RestartStep("reopen", False, self.clock() - began, None, detail))
            self._fail(f"restart of {self.name} failed: the bus is {detail}")
            return
        self.steps.append(RestartStep("reopen", True, self.clock() - began, None, "bus open again"))


def restart_bus(component: Component, source: Reopenable | None = None, *,
                runner: Runner = subprocess.run, clock: Clock = time.monotonic,
                sleep: Callable[[float], None] = time.sleep, command_timeout_s: float = 5.0,
                reopen_timeout_s: float = 2.0) -> BusRestartReport:
    """Restart the bus ``component``: for socketcan the interface down
    (restart-ms) and up, then the Bus of ``source`` closed and reopened."""
    if component.kind is not Kind.BUS:
        raise AdapterError(f"{component.id} is a {component.kind.value}, not a bus")
    return _Restart(component, source, runner, clock, sleep, command_timeout_s,
                    reopen_timeout_s).run()


__all__ = ["BusRestartReport", "Reopenable", "RestartStep", "Runner", "restart_bus"]
