"""The agent loop with a fake clock over scripted observer states: settle,
suspension during repair, reset after, persistence, rate limit, safe state."""

from __future__ import annotations

from candiag.agent import AgentCore, Phase
from candiag.model.types import ObserverState
from candiag.monitor import Monitor
from candiag.observers.base import ObserverLogic

OK, VIOLATED, UNKNOWN = ObserverState.OK, ObserverState.VIOLATED, ObserverState.UNKNOWN


class Scripted(ObserverLogic):
    """An observer whose state the test sets; reset() makes it unknown until
    the test says otherwise (like a real observer that must watch again)."""

    def __init__(self, spec):
        super().__init__(spec)
        self.wanted = OK

    def _reset(self, now):
        self.wanted = UNKNOWN

    def evaluate(self, now):
        return self.wanted, "scripted", now


class Harness:
    def __init__(self, model, settle_s=0.5, **kw):
        self.events = []
        logics = {oid: Scripted(spec) for oid, spec in model.observers.items()}
        self.monitor = Monitor(model, settle_s, logics)
        self.core = AgentCore(model, self.monitor, lambda verb, f: self.events.append((verb, f)), **kw)
        self.now = 0.0
        self.core.start(0.0)
        self.set_all(OK)

    def set_all(self, state):
        for logic in self.monitor.logics.values():
            logic.wanted = state

    def set(self, states):
        for oid, state in states.items():
            self.monitor.logics[oid].wanted = state

    def run(self, seconds, step=0.05):
        decisions = []
        end = self.now + seconds
        while self.now < end - 1e-9:
            self.now = round(self.now + step, 6)
            decision = self.core.tick(self.now)
            if decision is not None:
                decisions.append((self.now, decision))
        return decisions

    def verbs(self, *names):
        return [(v, f) for v, f in self.events if v in names]


def deadlock_motion(h):
    h.set({"motion_delta": VIOLATED, "motion_progress": VIOLATED, "can_drive_calls": VIOLATED,
           "motion_calls": VIOLATED})


def test_diagnosis_waits_for_the_settle_time_then_plans(robot):
    h = Harness(robot, settle_s=0.5)
    assert h.run(1.0) == []
    deadlock_motion(h)
    early = h.run(0.4)
    assert early == []  # not stable yet
    decisions = h.run(0.3)
    assert len(decisions) == 1
    at, decision = decisions[0]
    assert decision.plan.stop == ("BehaviorEngine", "Motion") and at >= 1.55
    assert h.core.phase is Phase.REPAIRING
    diag = h.verbs("diagnosis")[-1][1]
    assert diag["components"] == ["Motion"]


def test_no_diagnosis_during_repair_then_reset_and_recovery(robot):
    h = Harness(robot, settle_s=0.5)
    h.run(0.5)
    deadlock_motion(h)
    assert len(h.run(1.0)) == 1
    h.set_all(VIOLATED)  # the repair itself violates observers
    assert h.run(5.0) == []  # suspended: nothing diagnosed
    n_diag = len(h.verbs("diagnosis"))
    h.core.repair_done(h.now, ok=True)
    assert all(l.state is UNKNOWN for l in h.monitor.logics.values())  # reset
    assert h.core.phase is Phase.VERIFYING
    h.set_all(OK)
    h.run(0.2)
    assert h.core.phase is Phase.WATCHING
    assert len(h.verbs("diagnosis")) == n_diag
    rec = h.verbs("recovered")
    assert len(rec) == 1 and rec[0][1]["components"] == ["Motion"]


def test_a_persisting_fault_tries_the_next_ranked_diagnosis(robot):
    h = Harness(robot, settle_s=0.2)
    h.run(0.5)
    # only BE's calls to Motion fail: {BehaviorEngine, CAN, Motion, mqtt}-ish conflict, several size-1 diagnoses
    h.set({"motion_calls": VIOLATED})
    first = h.run(0.5)
    assert len(first) == 1
    ranked = h.verbs("diagnosis")[-1][1]["ranked"]
    assert len(ranked) >= 2
    h.core.repair_done(h.now, ok=True)
    h.set_all(OK)
    h.set({"motion_calls": VIOLATED})  # it comes back
    assert h.run(1.2) == []  # what was restarted gets its grace time to come up
    second = h.run(1.0)
    assert len(second) == 1
    persisted = h.verbs("persisted")
    assert persisted and persisted[-1][1]["next"] == ranked[1]
    assert second[0][1].plan.diagnosis == tuple(ranked[1])


def test_rate_limit_gives_up_runs_safe_state_and_never_storms(robot):
    from dataclasses import replace

    from candiag.model.types import Model, RateLimit, RepairSettings

    wm = robot.components["WorldModel"]
    limited = replace(wm, repair=RepairSettings((5, 5), 10, RateLimit(burst=2, interval_s=60),
                                                ("robotctl", "safe-stop")))
    model = Model(robot.name, {**robot.components, "WorldModel": limited}, robot.connections,
                  robot.observers)
    h = Harness(model, settle_s=0.2)
    h.run(0.3)
    plans, safe = 0, []
    for _ in range(6):  # WorldModel keeps crashing
        h.set({"worldmodel_alive": VIOLATED, "world_state": VIOLATED})
        for _, decision in h.run(1.0):
            if decision.plan is not None:
                plans += 1
                h.core.repair_done(h.now, ok=True)
            safe.extend(decision.safe_state)
        h.set_all(OK)
        h.run(0.3)
    assert plans == 2
    assert safe == [("WorldModel", ("robotctl", "safe-stop"))]
    assert [f["component"] for v, f in h.verbs("gave up")] == ["WorldModel"]
    assert [f["component"] for v, f in h.verbs("permanent fault")] == ["WorldModel"]
    assert "WorldModel" in h.core.status()["given_up"]


def test_rate_limit_history_survives_a_restart(robot):
    h = Harness(robot, settle_s=0.2, history={"WorldModel": [0.0, 0.1, 0.2]})
    h.run(0.3)
    h.set({"worldmodel_alive": VIOLATED, "world_state": VIOLATED})
    decisions = h.run(1.0)
    assert all(d.plan is None for _, d in decisions)
    assert h.verbs("gave up")


def test_dry_run_plans_but_changes_nothing(robot):
    h = Harness(robot, settle_s=0.2, dry_run=True)
    h.run(0.3)
    deadlock_motion(h)
    decisions = h.run(1.0)
    assert len(decisions) == 1 and decisions[0][1].dry_run
    assert h.core.phase is Phase.WATCHING
    assert h.run(1.0) == []  # the same violations are not diagnosed again
    assert h.verbs("plan")[-1][1]["dry_run"] is True


def test_recovered_fault_free_system_reports_all_services_work(robot):
    h = Harness(robot, settle_s=0.2, dry_run=True)
    h.run(0.3)
    h.set({"worldmodel_alive": VIOLATED})
    h.run(0.5)
    h.set_all(OK)
    h.run(0.5)
    assert h.verbs("diagnosis")[-1][1] == {"components": [], "text": "all services work properly"}


def test_a_stall_of_the_agent_is_no_evidence_and_what_comes_after_is(robot):
    from candiag.monitor import Stall

    h = Harness(robot, settle_s=0.5)
    h.run(1.0)
    h.set_all(VIOLATED)  # what the stalled seconds look like: the robot silent
    h.core.stalled(Stall("agent", 1.0, 4.0))  # the loop sees its gap before it ticks
    assert h.verbs("stalled") == [("stalled", {"source": "agent", "at": 1.0, "ms": 3000.0})]
    assert all(l.state is UNKNOWN for l in h.monitor.logics.values())  # re-armed
    assert h.monitor.violated() == []
    h.now = 4.0
    h.set_all(OK)  # watching again: all is well
    assert h.run(2.0) == []
    assert h.verbs("diagnosis", "plan") == []
    deadlock_motion(h)  # a fault after the stall is diagnosed as ever
    (decision,) = h.run(1.0)
    assert h.verbs("diagnosis")[-1][1]["components"] == ["Motion"]


def test_without_the_stall_the_same_silence_is_diagnosed(robot):
    # the twin of the test above: the same observations, not known as a stall
    h = Harness(robot, settle_s=0.5)
    h.run(1.0)
    h.set_all(VIOLATED)
    assert h.run(1.0)
    assert h.verbs("diagnosis")


def test_a_stall_during_verification_is_no_time_to_recover_in(robot):
    from candiag.monitor import Stall

    h = Harness(robot, settle_s=0.2, verify_s=2.0)
    h.run(0.3)
    deadlock_motion(h)
    assert len(h.run(1.0)) == 1
    h.core.repair_done(h.now, ok=True)
    deadline = h.core._verify_deadline
    h.core.stalled(Stall("agent", h.now, h.now + 1.5))
    h.now += 1.5
    assert h.core._verify_deadline == deadline + 1.5
    h.set_all(OK)
    h.run(0.2)
    assert h.verbs("recovered") and not h.verbs("not recovered")


def test_a_foreign_sync_flood_restarts_the_producer_once_then_is_a_permanent_fault(robot):
    h = Harness(robot, settle_s=0.2)
    h.run(0.3)
    h.set({"sync": VIOLATED})  # SYNC far faster than the CAN service sends it
    (first,) = h.run(0.5)
    assert first[1].plan.diagnosis == ("CAN",)
    assert h.verbs("diagnosis")[-1][1]["ranked"][:2] == [["CAN"], ["can0.foreign"]]
    h.core.repair_done(h.now, ok=True)
    h.set_all(OK)
    h.set({"sync": VIOLATED})  # the frames went on: the restart changed nothing
    decisions = h.run(3.0)
    assert [d for _, d in decisions if d.plan is not None] == []  # no second restart
    assert h.verbs("persisted")[-1][1]["next"] == ["can0.foreign"]
    (fault,) = h.verbs("permanent fault")
    assert fault[1]["component"] == "can0.foreign" and fault[1]["reason"] == "not restartable"
    assert fault[1]["description"] == "a transmitter the model does not name"
    assert h.core.phase is Phase.WATCHING and "can0.foreign" in h.core.status()["given_up"]
    # the flood goes on for minutes, the other observers flap: still no restart
    for _ in range(4):
        h.set({"drive_tpdo1_rate": VIOLATED})
        h.run(h.core.verify_s)
        h.set({"drive_tpdo1_rate": OK})
        decisions += h.run(h.core.verify_s)
    assert [d for _, d in decisions if d.plan is not None] == []
    assert len(h.verbs("plan")) == 1
    # the flood pauses (all ok again), then comes back a while later: what
    # did not help then does not help now
    h.set_all(OK)
    h.run(1.0)
    assert h.verbs("diagnosis")[-1][1]["text"] == "all services work properly"
    h.run(3 * h.core.verify_s)
    h.set({"sync": VIOLATED})
    decisions = h.run(3.0)
    assert [d for _, d in decisions if d.plan is not None] == []
    assert len(h.verbs("plan")) == 1
    assert h.verbs("persisted")[-1][1]["next"] == ["can0.foreign"]


def test_frames_beside_an_intact_cadence_are_reported_with_no_restart_at_all(robot):
    """The foreign transmitter's own evidence (observers/cadence.py): the
    healthy producer is never restarted, not even once (issue 11)."""
    h = Harness(robot, settle_s=0.2)
    h.run(0.3)
    h.set({"sync": VIOLATED, "sync.foreign": VIOLATED})
    decisions = h.run(3.0)
    assert [d for _, d in decisions if d.plan is not None] == []
    assert h.verbs("plan") == []
    (fault,) = h.verbs("permanent fault")
    assert fault[1]["component"] == "can0.foreign" and fault[1]["reason"] == "not restartable"
    assert h.verbs("diagnosis")[-1][1]["ranked"][0] == ["can0.foreign"]


def test_a_repair_that_changed_nothing_is_not_repeated_as_is(robot):
    h = Harness(robot, settle_s=0.2)
    h.run(0.3)
    h.set({"worldmodel_alive": VIOLATED})  # one diagnosis only: {WorldModel}
    (first,) = h.run(0.5)
    assert first[1].plan.diagnosis == ("WorldModel",)
    h.core.repair_done(h.now, ok=True)
    h.set_all(OK)
    h.set({"worldmodel_alive": VIOLATED})  # never seen alive after its restart
    assert h.run(3.0) == []
    assert h.verbs("not repaired")[-1][1] == {
        "components": ["WorldModel"], "reason": "its repair did not change what was seen"}
    assert len(h.verbs("plan")) == 1


def test_status_counts_diagnoses_and_repairs_and_holds_the_abnormal_until_recovered(robot):
    h = Harness(robot, settle_s=0.5)
    h.run(0.5)
    status = h.core.status()
    assert (status["diagnoses"], status["repairs"], status["abnormal"]) == (0, {}, [])
    deadlock_motion(h)
    h.run(1.0)
    assert h.core.status()["diagnoses"] == 1
    assert h.core.status()["abnormal"] == ["Motion"]  # during the repair too
    h.core.repair_done(h.now, ok=False)
    assert h.core.status()["repairs"] == {"Motion": {"ok": 0, "failed": 1}}
    assert h.core.status()["abnormal"] == ["Motion"]  # verifying: not recovered yet
    h.set_all(OK)
    h.run(0.2)
    status = h.core.status()
    assert status["abnormal"] == [] and status["diagnoses"] == 1
    assert status["repairs"] == {"Motion": {"ok": 0, "failed": 1}}


def test_a_degraded_bus_is_a_permanent_fault_reported_and_nothing_restarted(robot):
    h = Harness(robot, settle_s=0.2)
    h.run(0.3)
    h.set({"can0_state": VIOLATED})  # error frames at 100/s, every frame still gets through
    decisions = h.run(1.0)
    assert [d for _, d in decisions if d.plan is not None] == []
    (diagnosis,) = h.verbs("diagnosis")
    assert diagnosis[1]["components"] == ["can0"] and diagnosis[1]["modes"] == {"can0": "degraded"}
    (fault,) = h.verbs("permanent fault")
    assert fault[1]["component"] == "can0" and fault[1]["mode"] == "degraded"
    assert fault[1]["reason"] == "degraded: not fixed by a restart"
    assert h.verbs("plan") == [] and h.core.status()["last_diagnosis"]["modes"] == {"can0": "degraded"}
    assert "can0" not in h.core.status()["given_up"]  # a restart may still fix it in another mode
    # the frames stop too: now the bus is dead, and a dead bus is restarted
    h.set_all(OK)
    h.run(h.core.verify_s * 3)
    h.set({o: VIOLATED for o in robot.observers
           if robot.observers[o].connection is not None
           and robot.connections[robot.observers[o].connection].via == "can0"})
    decisions = [d for _, d in h.run(1.0) if d.plan is not None]
    assert decisions and "can0" in decisions[0].plan.restart, decisions
    assert h.verbs("diagnosis")[-1][1]["modes"]["can0"] == "dead"
