"""The agent's loop (pure): the paper's section 4 with a fake-able clock.

    WATCHING --stable snapshot with violations--> diagnose --plan--> REPAIRING
    REPAIRING --repair_done()--> observers reset --> VERIFYING
    VERIFYING --every violated observer ok again--> WATCHING (recovered)
              --a stable violation--> diagnose again (same diagnosis: the
                next-ranked one), or after the verify bound: WATCHING

No diagnosis runs during a repair. A stall (the agent's loop, or a
reader, not looking for longer than a bound: CPU starvation, a paused VM,
a debugger) is no evidence: :meth:`stalled` re-arms the observers and only
what is seen after it is diagnosed. Repairs are rate-limited per component
(like systemd's StartLimitBurst/StartLimitIntervalSec): past the limit the
component is given up, its safe-state action is requested and a permanent
fault is reported; it is never repaired again by this agent.

The core decides; the edge (candiag.agent.runner) executes: :meth:`tick`
returns the :class:`Decision` to carry out (a repair plan, safe-state
commands), and every event goes to the ``emit`` callback (the event log).
"""

from __future__ import annotations

import enum
from collections import deque
from dataclasses import dataclass
from typing import Callable

from ..diagnosis import DiagnosisResult, Kernel
from ..model.types import Model, ObserverState
from ..monitor import Monitor, Stall
from ..repair import RepairPlan, plan_repair

Emit = Callable[[str, dict], None]


class Phase(str, enum.Enum):
    WATCHING = "watching"
    REPAIRING = "repairing"
    VERIFYING = "verifying"


@dataclass(frozen=True)
class Decision:
    """What the edge must do now."""

    plan: RepairPlan | None = None
    safe_state: tuple[tuple[str, tuple[str, ...]], ...] = ()  # (component, argv)
    dry_run: bool = False


@dataclass
class RepairRecord:
    started: float
    diagnosis: tuple[str, ...]
    rank: int
    violated: tuple[str, ...]
    plan: RepairPlan
    fault_at: float
    detect_at: float
    diagnosis_at: float
    done: float | None = None
    ok: bool | None = None
    recovered_at: float | None = None
    #: the top-ranked diagnosis when it was chosen (``diagnosis`` is the
    #: one of ``rank``)
    top: tuple[str, ...] = ()
    #: one of the violations it was for was seen ok after it: the repair
    #: changed what was seen
    changed: bool = False
    #: a fault reported, not repaired (nothing restartable): the last word
    #: on its violations until they clear, however long they last
    reported: bool = False


class AgentCore:
    def __init__(self, model: Model, monitor: Monitor, emit: Emit, *, verify_s: float | None = None,
                 dry_run: bool = False, history: dict[str, list[float]] | None = None,
                 grace_s: float | None = None) -> None:
        self.model = model
        self.monitor = monitor
        self.kernel = Kernel(model)
        self.emit = emit
        longest = max((o.window_ms for o in model.observers.values()), default=0.0) / 1e3
        self.verify_s = verify_s if verify_s is not None else max(3.0, 4 * longest + monitor.settle_s)
        self.dry_run = dry_run
        self.phase = Phase.WATCHING
        self.repairs: dict[str, deque[float]] = {
            c: deque(times) for c, times in (history or {}).items()}
        self.given_up: set[str] = set()
        self.current: RepairRecord | None = None
        self.last: RepairRecord | None = None
        self.last_result: DiagnosisResult | None = None
        self.last_diagnosis_at: float | None = None
        self._diagnosed_violations: tuple[str, ...] = ()
        self._first_violation_at: float | None = None
        self._verify_deadline = 0.0
        self._grace_until = 0.0
        #: after a repair, what was restarted gets this long to come up (and
        #: reconnect) before a violation is diagnosed again
        self.grace_s = grace_s if grace_s is not None else max(2 * monitor.settle_s, 1.5)
        self._announced_given_up: tuple[str, ...] = ()
        #: per top-ranked diagnosis, the last repair for it that changed
        #: nothing seen, or the fault reported for it instead
        self._futile: dict[tuple[str, ...], RepairRecord] = {}
        #: for the metrics: diagnoses run, repairs ended per component and
        #: result ("ok", "failed"), and the components held abnormal now (the
        #: chosen diagnosis, until its violations end or it recovered)
        self.diagnoses = 0
        self.repair_results: dict[str, dict[str, int]] = {}
        self.abnormal: tuple[str, ...] = ()
        #: (component, mode) reported as a permanent fault in a mode that a
        #: restart does not fix, until every observer is ok again
        self._reported: set[tuple[str, str | None]] = set()

    # -- the loop ---------------------------------------------------------------
    def start(self, now: float) -> None:
        self.monitor.reset(now)
        self.emit("started", {"settle_ms": round(self.monitor.settle_s * 1e3, 1),
                              "verify_ms": round(self.verify_s * 1e3, 1), "dry_run": self.dry_run})

    def stalled(self, stall: Stall) -> None:
        """Nothing was looked at from ``stall.since`` to ``stall.until``:
        report it, re-arm the observers (all, for the agent's own stall;
        a reader's were re-armed by the monitor) and forget the violations
        seen so far, so that a diagnosis rests only on what comes after."""
        self.emit("stalled", {"source": stall.source, "at": round(stall.since, 6),
                              "ms": round((stall.until - stall.since) * 1e3, 1)})
        if stall.source == "agent":
            self.monitor.reset(stall.until)
        self._first_violation_at = None
        if self.phase is Phase.VERIFYING:  # the stall was no time to recover in
            length = stall.until - stall.since
            self._verify_deadline += length
            self._grace_until = max(self._grace_until + length, stall.until)

    def tick(self, now: float) -> Decision | None:
        changes = self.monitor.tick(now)
        for stall in self.monitor.stalls():
            self.stalled(stall)
        for change in changes:
            self.emit(change.state.value, {"observer": change.observer, "at": round(change.at, 6),
                                           "detail": change.detail})
            if change.state is ObserverState.VIOLATED and self._first_violation_at is None:
                self._first_violation_at = change.at
        for notice in self.monitor.notices():
            self.emit("notice", {"observer": notice.observer, "at": round(notice.at, 6),
                                 "what": notice.what})
        if self.phase is Phase.REPAIRING:
            return None
        violated = tuple(self.monitor.violated())
        if self.phase is Phase.VERIFYING:
            return self._verify(now, violated)
        if not violated:
            self.abnormal = ()
            # (after a stall the observers are unknown: not yet a recovery)
            if self._diagnosed_violations and all(
                    self.monitor.logics[o].state is ObserverState.OK for o in self._diagnosed_violations):
                self._diagnosed_violations = ()
                if self.last is not None and self.last.reported:
                    self.last.reported, self.last.done = False, now
                self._reported.clear()
                self.emit("diagnosis", {"components": [], "text": "all services work properly"})
            self._first_violation_at = None
            return None
        if not self.monitor.stable(now) or violated == self._diagnosed_violations:
            return None
        return self._diagnose_and_plan(now, violated)

    def _verify(self, now: float, violated: tuple[str, ...]) -> Decision | None:
        record = self.current
        assert record is not None
        states = self.monitor.states()
        if not record.changed and any(states[o] is ObserverState.OK for o in record.violated):
            record.changed = True
        if not violated and all(states[o] is ObserverState.OK for o in record.violated):
            record.recovered_at = now
            self.abnormal = ()
            self.emit("recovered", {"components": list(record.diagnosis),
                                    "recover_ms": round((now - record.fault_at) * 1e3, 1)})
            self._finish_verify()
            return None
        if violated and self.monitor.stable(now) and violated != self._diagnosed_violations \
                and now >= self._grace_until:
            return self._diagnose_and_plan(now, violated)
        if now >= self._verify_deadline:
            self.emit("not recovered", {"components": list(record.diagnosis),
                                        "violated": list(violated),
                                        "after_ms": round((now - (record.done or now)) * 1e3, 1)})
            self._finish_verify()
        return None

    def _finish_verify(self) -> None:
        self.phase = Phase.WATCHING
        self.last = self.current
        self.current = None
        self._diagnosed_violations = tuple(self.monitor.violated())
        self._first_violation_at = None

    # -- diagnosis and the choice of repair -----------------------------------
    def _diagnose_and_plan(self, now: float, violated: tuple[str, ...]) -> Decision | None:
        self._diagnosed_violations = violated
        states = {o: s for o, s in self.monitor.states().items() if s is not ObserverState.UNKNOWN}
        result = self.kernel.diagnose(states)
        self.last_result = result
        self.last_diagnosis_at = now
        self.diagnoses += 1
        ranked = result.diagnoses(20)
        self.emit("diagnosis", {
            "components": list(ranked[0].components) if ranked else [],
            "modes": dict(zip(ranked[0].components, ranked[0].modes)) if ranked else {},
            "count": result.count, "violated": list(violated),
            "conflicts": [list(c.components) for c in result.conflicts],
            "unexplained": list(result.unexplained),
            "ranked": [list(d.components) for d in ranked[:5]]})
        if not ranked:
            return None
        rank = 0
        top = ranked[0].components
        previous = self.current or self.last
        persisted = previous is not None and top == previous.top and (
            previous.reported or now - (previous.done or now) <= self.verify_s)
        if not persisted:  # it came back: what did not help it before will not now
            previous = self._futile.get(top)
            persisted = previous is not None and now - (previous.done or now) <= \
                self._memory_s(top)
        if persisted:
            assert previous is not None
            if previous.plan.steps and not previous.changed:
                self._futile[top] = previous  # its repair changed nothing
            # the same fault persisted after its repair: the next-ranked
            # diagnosis; past the last, the last again only where the repair
            # changed what was seen (a crash loop: the rate limit bounds it)
            # or where it was reported, not repaired
            rank = previous.rank + 1
            if rank >= len(ranked):
                if not previous.plan.steps and previous.diagnosis in [d.components for d in ranked]:
                    rank = [d.components for d in ranked].index(previous.diagnosis)
                elif not previous.changed:
                    return self._unchanged(now, previous)
                else:
                    rank = len(ranked) - 1
            self.emit("persisted", {"components": list(previous.diagnosis), "next_rank": rank,
                                    "next": list(ranked[rank].components)})
        chosen = ranked[rank].components
        self.abnormal = chosen
        plan = plan_repair(self.model, chosen, dict(zip(chosen, ranked[rank].modes)))
        members = plan.restart
        blocked = self._rate_limit(now, chosen)
        if blocked:
            if persisted and previous is not None:
                previous.done = now  # still the last word on these violations
            return self._give_up(now, blocked)
        if not plan.steps:  # nothing candiag may restart: a fault to report, not to repair
            return self._cannot_repair(now, RepairRecord(
                now, chosen, rank, violated, plan, fault_at=now, detect_at=now, diagnosis_at=now,
                done=now, ok=False, top=top, reported=True))
        if self.dry_run:
            self.emit("plan", {**plan.to_json(), "dry_run": True})
            return Decision(plan=plan, dry_run=True)
        for comp in members:
            self.repairs.setdefault(comp, deque()).append(now)
        self.emit("plan", plan.to_json())
        fault_at = self._first_violation_at if self._first_violation_at is not None else now
        self.current = RepairRecord(now, chosen, rank, violated, plan, fault_at=fault_at,
                                    detect_at=fault_at, diagnosis_at=now, top=top)
        self.phase = Phase.REPAIRING
        return Decision(plan=plan)

    def _cannot_repair(self, now: float, record: RepairRecord) -> Decision | None:
        """The chosen diagnosis has nothing candiag may restart (an observe
        service, a CAN node, a bus's foreign transmitter): a permanent fault,
        with its safe state. Kept as the last repair, so that while the same
        fault persists the innocent top-ranked one is not restarted again."""
        if self.phase is Phase.VERIFYING:
            self._finish_verify()
        self.last = self._futile[record.top] = record
        report = record.plan.report  # not given up: in another mode, a restart may fix it
        new = [c for c in record.diagnosis if c not in self.given_up
               and (c, record.plan.modes.get(c)) not in self._reported]
        self.given_up.update(c for c in record.diagnosis if c not in report)
        self._reported.update((c, record.plan.modes.get(c)) for c in report)
        safe = []
        for comp in new:
            component = self.model.components[comp]
            mode = record.plan.modes.get(comp)
            self.emit("permanent fault", {
                "component": comp, "mode": mode,
                "reason": (f"{mode}: not fixed by a restart" if comp in record.plan.report
                           else "not restartable"),
                "description": component.params.get("description"), "rank": record.rank,
                "violated": list(record.violated)})
            if component.repair.safe_state:
                safe.append((comp, component.repair.safe_state))
        if not new:
            return None
        return Decision(safe_state=tuple(safe), dry_run=self.dry_run)

    def _memory_s(self, diagnosis: tuple[str, ...]) -> float:
        """How long a repair that did not help is remembered: the longest
        rate-limit interval of the components (the time a repair counts)."""
        return max((self.model.components[c].repair.rate_limit.interval_s for c in diagnosis),
                   default=0.0)

    def _unchanged(self, now: float, previous: RepairRecord) -> Decision | None:
        """Every ranked diagnosis was tried and the last repair did not
        change what was seen: not repeated as it was."""
        previous.done = now  # still the last word on these violations
        self.emit("not repaired", {"components": list(previous.diagnosis),
                                   "reason": "its repair did not change what was seen"})
        return None

    def _rate_limit(self, now: float, diagnosis: tuple[str, ...]) -> list[str]:
        blocked = []
        for comp in diagnosis:
            if comp in self.given_up:
                blocked.append(comp)
                continue
            limit = self.model.components[comp].repair.rate_limit
            times = self.repairs.setdefault(comp, deque())
            while times and times[0] < now - limit.interval_s:
                times.popleft()
            if len(times) >= limit.burst:
                blocked.append(comp)
        return blocked

    def _give_up(self, now: float, blocked: list[str]) -> Decision | None:
        new = [c for c in blocked if c not in self.given_up]
        self.given_up.update(blocked)
        if not new:
            key = tuple(sorted(blocked))
            if key != self._announced_given_up:
                self._announced_given_up = key
                self.emit("not repaired", {"components": sorted(blocked), "reason": "given up before"})
            return None
        safe = []
        for comp in new:
            component = self.model.components[comp]
            limit = component.repair.rate_limit
            self.emit("gave up", {"component": comp, "burst": limit.burst,
                                  "interval_s": limit.interval_s,
                                  "safe_state": list(component.repair.safe_state)})
            self.emit("permanent fault", {"component": comp})
            if component.repair.safe_state:
                safe.append((comp, component.repair.safe_state))
        return Decision(safe_state=tuple(safe), dry_run=self.dry_run)

    # -- the edge reports back ----------------------------------------------------
    def repair_done(self, now: float, ok: bool, detail: dict | None = None) -> None:
        record = self.current
        if record is None:
            return
        record.done, record.ok = now, ok
        for comp in record.diagnosis:
            counts = self.repair_results.setdefault(comp, {"ok": 0, "failed": 0})
            counts["ok" if ok else "failed"] += 1
        self.emit("repaired" if ok else "repair failed",
                  {"components": list(record.diagnosis),
                   "duration_ms": round((now - record.started) * 1e3, 1), **(detail or {})})
        self.monitor.reset(now)
        self.phase = Phase.VERIFYING
        self._verify_deadline = now + self.verify_s
        self._grace_until = now + self.grace_s
        self._diagnosed_violations = ()
        self._first_violation_at = None

    def status(self) -> dict:
        last = self.current or self.last
        return {
            "phase": self.phase.value,
            "given_up": sorted(self.given_up),
            "last_diagnosis": None if self.last_result is None else {
                "at": self.last_diagnosis_at,
                "components": list(self.last_result.first().components)
                if self.last_result.conflicts else [],
                "modes": dict(zip(self.last_result.first().components,
                                  self.last_result.first().modes))
                if self.last_result.conflicts else {},
                "count": self.last_result.count},
            "last_repair": None if last is None else {
                "components": list(last.diagnosis), "rank": last.rank, "started": last.started,
                "done": last.done, "ok": last.ok, "recovered_at": last.recovered_at,
                "restart": list(last.plan.restart)},
            "diagnoses": self.diagnoses,
            "repairs": {c: dict(r) for c, r in sorted(self.repair_results.items())},
            "abnormal": list(self.abnormal),
        }
