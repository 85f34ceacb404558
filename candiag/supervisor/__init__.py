"""The service supervisor: how repair stops and starts services.

One backend per way a service is run (``Component.params["backend"]``)::

    process   candiag launches the argv itself (process.py)
    systemd   systemctl start/stop/show on a unit (systemd.py)
    observe   found by pid file or name, never signalled (observe.py)

Backends are loaded lazily from :data:`BACKENDS` (name -> (module, class)).
Every OS effect goes through one :class:`~.os_effects.Effects` object;
tests pass :class:`~.os_effects.RecordingEffects`.

Stopping follows the paper (section 4): SIGINT to the service's process
group, after ``stop_delays_s[0]`` SIGTERM, after ``stop_delays_s[1]``
SIGKILL, returning as soon as the group is gone. :meth:`Supervisor.execute`
runs a repair plan (``.steps`` of ``.action``/``.component``) and never
leaves what it stopped stopped: it restarts it even after a failed step.

Log lines (``logging.getLogger("candiag.supervisor...")``) start with a
verb: ``spawned:``, ``running:``, ``sent:``, ``stopped:``, ``gave up:``,
``exited:``, ``found:``, ``lost:``, ``start failed:``, ``stop failed:``,
``step done:``, ``step failed:``, ``step skipped:``, ``repair done:``.
"""

from __future__ import annotations

import enum
import importlib
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Protocol

from ..errors import AdapterError
from ..model.types import Backend, Component, Model
from .os_effects import Effects, OsEffects

logger = logging.getLogger(__name__)

__all__ = [
    "BACKENDS", "ExecutionResult", "NotRestartableError", "PlanStep", "ReadyCheck", "Service",
    "ServiceState", "StartError", "StartResult", "StepRecord", "StopError", "StopResult",
    "Supervisor", "SupervisorError",
]


# -- errors -------------------------------------------------------------------


class SupervisorError(AdapterError):
    """A service could not be started, stopped or found."""


class StartError(SupervisorError):
    """A start failed: the process exited (``exit_code``), was not ready in
    time, or could not be spawned. ``log_tail`` holds the last lines of the
    service's log."""

    def __init__(self, service: str, reason: str, *, exit_code: int | None = None,
                 log_tail: Iterable[str] = ()) -> None:
        self.service = service
        self.reason = reason
        self.exit_code = exit_code
        self.log_tail = tuple(log_tail)
        text = f"start failed: service={service}: {reason}"
        if self.log_tail:
            text += "; last log lines:\n  " + "\n  ".join(self.log_tail)
        super().__init__(text)


class StopError(SupervisorError):
    """A stop failed: the process group survived SIGKILL, or systemctl
    failed. ``result`` is the :class:`StopResult` so far, if any."""

    def __init__(self, message: str, result: "StopResult | None" = None) -> None:
        self.result = result
        super().__init__(message)


class NotRestartableError(SupervisorError):
    """The service is observe-only: candiag never signals or starts it."""


# -- states -------------------------------------------------------------------


class ServiceState(str, enum.Enum):
    """A supervised service's life, as supervisord names it."""

    STOPPED = "stopped"    # not running, and that is expected
    STARTING = "starting"  # spawned, not yet up by its criterion
    RUNNING = "running"
    STOPPING = "stopping"  # signals are being sent
    EXITED = "exited"      # it ended without candiag stopping it
    FATAL = "fatal"        # its start failed, or it survived SIGKILL


_S = ServiceState
TRANSITIONS: Mapping[ServiceState, frozenset[ServiceState]] = {
    _S.STOPPED: frozenset({_S.STARTING, _S.RUNNING}),
    _S.STARTING: frozenset({_S.RUNNING, _S.FATAL}),
    _S.RUNNING: frozenset({_S.STOPPING, _S.EXITED}),
    _S.STOPPING: frozenset({_S.STOPPED, _S.FATAL}),
    _S.EXITED: frozenset({_S.STARTING, _S.RUNNING, _S.STOPPING, _S.STOPPED}),
    _S.FATAL: frozenset({_S.STARTING, _S.RUNNING, _S.STOPPING, _S.STOPPED, _S.EXITED}),
}


class Lifecycle:
    """The state machine of one service; refuses transitions not in
    :data:`TRANSITIONS` (a bug in a backend, not an OS failure)."""

    def __init__(self, service: str, state: ServiceState = ServiceState.STOPPED) -> None:
        self.service = service
        self.state = state

    def to(self, new: ServiceState) -> None:
        if new is self.state:
            return
        if new not in TRANSITIONS[self.state]:
            raise SupervisorError(
                f"bad transition: service={self.service} from={self.state.name} to={new.name}")
        logger.debug("state: service=%s from=%s to=%s", self.service, self.state.name, new.name)
        self.state = new


# -- results --------------------------------------------------------------------


@dataclass(frozen=True)
class StopResult:
    """What a stop did. ``signals`` are (name, seconds after the stop
    began); ``escalated_to`` is the last signal if it was more than SIGINT;
    ``via`` is ``"signals"`` or ``"systemctl"``."""

    service: str
    signals: tuple[tuple[str, float], ...] = ()
    duration_s: float = 0.0
    escalated_to: str | None = None
    already_stopped: bool = False
    gave_up: bool = False
    exit_code: int | None = None
    via: str = "signals"

    @property
    def last_signal(self) -> str | None:
        return self.signals[-1][0] if self.signals else None


@dataclass(frozen=True)
class StartResult:
    """What a start did: the pid, how long until up, and by which criterion
    (``"grace"``, ``"ready"`` or ``"already running"``)."""

    service: str
    pid: int | None
    duration_s: float
    by: str


#: A readiness criterion: called repeatedly during a start; True means up.
ReadyCheck = Callable[[], bool]


class Service(Protocol):
    """What every backend offers the :class:`Supervisor`."""

    id: str

    @property
    def state(self) -> ServiceState: ...

    def start(self, ready: ReadyCheck | None = None) -> StartResult: ...

    def stop(self) -> StopResult: ...

    def pid(self) -> int | None: ...

    def is_running(self) -> bool: ...


#: Backend name -> (module, class); each class takes
#: ``(component, *, effects, log_dir, grace_s)``.
BACKENDS: dict[str, tuple[str, str]] = {
    Backend.PROCESS.value: ("candiag.supervisor.process", "ProcessService"),
    Backend.SYSTEMD.value: ("candiag.supervisor.systemd", "SystemdService"),
    Backend.OBSERVE.value: ("candiag.supervisor.observe", "ObservedService"),
}


def load_backend(name: str) -> type:
    try:
        module, cls = BACKENDS[name]
    except KeyError:
        raise SupervisorError(
            f"unknown backend: {name} (known: {', '.join(sorted(BACKENDS))})") from None
    try:
        return getattr(importlib.import_module(module), cls)
    except (ImportError, AttributeError) as exc:
        raise SupervisorError(f"cannot load backend {name}: {module}.{cls}: {exc}") from exc


# -- plans --------------------------------------------------------------------


class StepLike(Protocol):
    """A plan step: ``action`` (``"stop"``, ``"start"``, ``"reinit"``, ...,
    a str or a str enum) and the ``component`` id."""

    @property
    def action(self) -> Any: ...

    @property
    def component(self) -> str: ...


@dataclass(frozen=True)
class PlanStep:
    """A minimal step, for plans built by hand and for recovery starts."""

    action: str
    component: str
    kind: Any = None


#: Runs a step the supervisor does not (reinit a node, reopen a bus);
#: returns anything, raises on failure.
StepExecutor = Callable[[StepLike], object]


@dataclass(frozen=True)
class StepRecord:
    """One executed step. ``started_at`` is the effects' monotonic time;
    ``recovery`` marks starts added to undo stops of a failed plan;
    ``skipped`` steps were not tried (``error`` says why)."""

    action: str
    component: str
    started_at: float
    duration_s: float
    ok: bool
    error: str | None = None
    result: object = None
    recovery: bool = False
    skipped: bool = False


@dataclass(frozen=True)
class ExecutionResult:
    """A plan's execution: every step, and what is left stopped."""

    steps: tuple[StepRecord, ...]
    not_started: tuple[str, ...]
    duration_s: float

    @property
    def ok(self) -> bool:
        return all(s.ok for s in self.steps) and not self.not_started

    @property
    def failed(self) -> tuple[StepRecord, ...]:
        return tuple(s for s in self.steps if not s.ok)


def _action_name(action: Any) -> str:
    return str(getattr(action, "value", action))


# -- the facade -----------------------------------------------------------------


class Supervisor:
    """Starts, stops and finds the services of a model.

    Every component with a ``backend`` param (services, and brokers candiag
    runs) gets a backend object. ``log_dir`` holds one ``<id>.log`` per
    process-backend service. ``grace_s`` is how long a process must stay
    alive to count as started when no ready check is given. ``executors``
    maps other actions (``"reinit"``, ``"cannot_restart"``, and ``"stop"``/
    ``"start"`` of components that are not services, e.g. a bus) to
    callables that take the step."""

    def __init__(self, model: Model, log_dir: str | Path, effects: Effects | None = None, *,
                 grace_s: float = 0.1,
                 executors: Mapping[str, StepExecutor] | None = None) -> None:
        self.model = model
        self.log_dir = str(log_dir)
        self.effects: Effects = effects if effects is not None else OsEffects()
        self.grace_s = grace_s
        self.executors = dict(executors or {})
        self._services: dict[str, Service] = {}
        for comp in model.components.values():
            if comp.backend is not None:
                self._services[comp.id] = self._make(comp)

    def _make(self, comp: Component) -> Service:
        cls = load_backend(comp.backend.value)  # type: ignore[union-attr]
        return cls(comp, effects=self.effects, log_dir=self.log_dir, grace_s=self.grace_s)

    # -- one service --------------------------------------------------------
    @property
    def services(self) -> tuple[str, ...]:
        return tuple(self._services)

    def service(self, component: str) -> Service:
        try:
            return self._services[component]
        except KeyError:
            raise SupervisorError(f"unknown service: {component} "
                                  f"(known: {', '.join(self._services) or 'none'})") from None

    def start(self, component: str, ready: ReadyCheck | None = None) -> StartResult:
        return self.service(component).start(ready)

    def stop(self, component: str) -> StopResult:
        return self.service(component).stop()

    def pid(self, component: str) -> int | None:
        return self.service(component).pid()

    def is_running(self, component: str) -> bool:
        return self.service(component).is_running()

    def state(self, component: str) -> ServiceState:
        return self.service(component).state

    def stop_all(self) -> dict[str, StopResult | SupervisorError]:
        """Stop every restartable service that runs, dependents first (a
        service before the services it strongly depends on)."""
        results: dict[str, StopResult | SupervisorError] = {}
        for cid in self._stop_order():
            svc = self._services[cid]
            try:
                results[cid] = svc.stop()
            except SupervisorError as exc:
                logger.error("stop failed: service=%s error=%s", cid, exc)
                results[cid] = exc
        return results

    def _stop_order(self) -> list[str]:
        todo = [c for c in reversed(self._services)
                if self.model.components[c].restartable]
        order: list[str] = []
        while todo:
            ready = [c for c in todo
                     if not any(d in todo and d != c for d in self.model.strong_dependents(c))]
            pick = ready[0] if ready else todo[0]  # a cycle: break it in reverse model order
            order.append(pick)
            todo.remove(pick)
        return order

    # -- plans --------------------------------------------------------------
    def execute(self, plan: object,
                ready: Callable[[str], ReadyCheck | None] | None = None) -> ExecutionResult:
        """Run ``plan`` (an object with ``.steps``, or an iterable of steps)
        in order. ``ready(component)`` may give a ready check per start
        (pass ``mapping.get`` for a dict).

        After a failed stop the remaining stops are skipped (so are the
        starts of what was not stopped); starts keep going after a failed
        start. At the end, everything this plan stopped and did not start
        again is started (in reverse stop order); ``not_started`` lists
        what could not be started."""
        steps: Iterable[StepLike] = getattr(plan, "steps", plan)  # type: ignore[assignment]
        t0 = self.effects.now()
        records: list[StepRecord] = []
        stopped: list[str] = []        # stopped by this plan, not yet started again
        not_stopped: set[str] = set()  # stop failed or skipped: do not start
        failed_start: set[str] = set()
        stopping_failed = False
        for step in steps:
            action, comp = _action_name(step.action), step.component
            if action == "stop" and stopping_failed:
                not_stopped.add(comp)
                records.append(self._skip(step, "an earlier stop failed"))
                continue
            if action in ("start", "reinit") and comp in not_stopped:
                records.append(self._skip(step, "it was not stopped"))
                continue
            record = self._run_step(step, ready)
            records.append(record)
            if action == "stop":
                if record.ok:
                    stopped.append(comp)
                else:
                    stopping_failed = True
                    not_stopped.add(comp)
            elif action in ("start", "reinit"):
                if comp in stopped:
                    stopped.remove(comp)
                if not record.ok:
                    failed_start.add(comp)
                else:
                    failed_start.discard(comp)
        for comp in reversed(stopped):
            record = self._run_step(PlanStep("start", comp), ready, recovery=True)
            records.append(record)
            if not record.ok:
                failed_start.add(comp)
        not_started = tuple(sorted(failed_start))
        result = ExecutionResult(tuple(records), not_started, self.effects.now() - t0)
        log = logger.info if result.ok else logger.error
        log("repair done: steps=%d failed=%d not_started=%s ms=%.0f", len(records),
            len(result.failed), ",".join(not_started) or "-", result.duration_s * 1000)
        return result

    def _skip(self, step: StepLike, why: str) -> StepRecord:
        action = _action_name(step.action)
        logger.warning("step skipped: action=%s component=%s reason=%s", action,
                       step.component, why.replace(" ", "_"))
        return StepRecord(action, step.component, self.effects.now(), 0.0, ok=False,
                          error=f"skipped: {why}", skipped=True)

    def _run_step(self, step: StepLike, ready: Callable[[str], ReadyCheck | None] | None,
                  recovery: bool = False) -> StepRecord:
        action, comp = _action_name(step.action), step.component
        began = self.effects.now()
        try:
            if comp in self._services and action == "stop":
                result: object = self._services[comp].stop()
            elif comp in self._services and action == "start":
                check = ready(comp) if ready is not None else None
                result = self._services[comp].start(check)
            elif action in self.executors:
                result = self.executors[action](step)
            else:
                raise SupervisorError(f"no executor: action={action} component={comp}")
        except Exception as exc:  # a step's failure is recorded, never lost
            took = self.effects.now() - began
            logger.error("step failed: action=%s component=%s ms=%.0f error=%s", action, comp,
                         took * 1000, exc, exc_info=not isinstance(exc, SupervisorError))
            return StepRecord(action, comp, began, took, ok=False, error=str(exc),
                              recovery=recovery)
        took = self.effects.now() - began
        logger.info("step done: action=%s component=%s ms=%.0f%s", action, comp, took * 1000,
                    " recovery=yes" if recovery else "")
        return StepRecord(action, comp, began, took, ok=True, result=result, recovery=recovery)
