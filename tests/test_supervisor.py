"""The service supervisor: real processes and signals, and the same logic
against the recording fake (exact signals, exact systemctl argv, fake clock)."""

from __future__ import annotations

import ast
import json
import logging
import os
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

from candiag.model import Model, parse_model
from candiag.supervisor import (
    BACKENDS, NotRestartableError, PlanStep, ServiceState, StartError, StopError, Supervisor,
    SupervisorError, TRANSITIONS, Lifecycle,
)
from candiag.supervisor.observe import find_process
from candiag.supervisor.os_effects import FakeBehaviour, ProcInfo, RecordingEffects, RunResult

PY = sys.executable


# -- fixtures and helpers ----------------------------------------------------------


@pytest.fixture(autouse=True)
def no_leaked_processes():
    """Fail a test that leaves a child process (or an unreaped zombie)."""
    me = psutil.Process()
    before = {p.pid for p in me.children(recursive=True)}
    yield
    leaked = [p for p in me.children(recursive=True) if p.pid not in before]
    described = []
    for proc in leaked:
        try:
            described.append(f"{proc.pid} {proc.status()} {proc.cmdline()}")
            proc.kill()
        except psutil.NoSuchProcess:
            continue
    for proc in leaked:
        try:
            os.waitpid(proc.pid, 0)
        except ChildProcessError:
            pass
    if described:
        pytest.fail("leaked child processes:\n  " + "\n  ".join(described))


PRELUDE = '''\
import os, signal, subprocess, sys, time
HERE = os.path.dirname(os.path.abspath(__file__))
NAME = os.path.splitext(os.path.basename(__file__))[0]
def journal(event):
    with open(os.path.join(HERE, "journal.txt"), "a") as f:
        f.write(f"{NAME} {event} {os.getpid()} {time.monotonic():.6f}\\n")
def ready():
    open(os.path.join(HERE, NAME + ".ready"), "w").close()
def idle():
    while True:
        time.sleep(0.005)
'''

OBEDIENT = '''
def on_int(*_):
    journal("stop")
    sys.exit(0)
signal.signal(signal.SIGINT, on_int)
print(f"hello from {NAME} cwd={os.getcwd()} X={os.environ.get('CANDIAG_X')}", flush=True)
journal("start")
ready()
idle()
'''

IGNORES_INT = '''
signal.signal(signal.SIGINT, signal.SIG_IGN)
ready()
idle()
'''

IGNORES_BOTH = '''
signal.signal(signal.SIGINT, signal.SIG_IGN)
signal.signal(signal.SIGTERM, signal.SIG_IGN)
ready()
idle()
'''

# The parent leaves at SIGINT; its child ignores SIGINT and stays in the group.
WITH_CHILD = '''
child_code = ("import signal, time; signal.signal(signal.SIGINT, signal.SIG_IGN); "
              f"open({os.path.join(HERE, 'child.ready')!r}, 'w').close(); time.sleep(60)")
child = subprocess.Popen([sys.executable, "-c", child_code])
with open(os.path.join(HERE, "child.pid"), "w") as f:
    f.write(str(child.pid))
signal.signal(signal.SIGINT, lambda *_: os._exit(0))
while not os.path.exists(os.path.join(HERE, "child.ready")):
    time.sleep(0.005)
ready()
idle()
'''

FAILS = '''
print("boom: missing config /etc/robot.yaml", flush=True)
sys.exit(3)
'''

# Refuses to start while a file <name>.fail exists.
FLAKY = '''
if os.path.exists(os.path.join(HERE, NAME + ".fail")):
    print("refusing to start", flush=True)
    sys.exit(3)
''' + OBEDIENT


def write_script(tmp_path: Path, name: str, body: str) -> list[str]:
    path = tmp_path / f"{name}.py"
    path.write_text(PRELUDE + body)
    return [PY, str(path)]


def make_model(services: dict[str, dict], connections: dict | None = None,
               delays: tuple[float, float] = (0.3, 0.3), start_timeout_s: float = 3.0) -> Model:
    doc = {"name": "t",
           "defaults": {"repair": {"stop_delays_s": list(delays), "start_timeout_s": start_timeout_s}},
           "services": services, "connections": connections or {}}
    return parse_model(json.dumps(doc))


def ready_file(tmp_path: Path, name: str):
    """A ready check for one start: the script touched <name>.ready."""
    path = tmp_path / f"{name}.ready"
    path.unlink(missing_ok=True)
    return path.exists


def journal(tmp_path: Path) -> list[tuple[str, str, int, float]]:
    path = tmp_path / "journal.txt"
    if not path.exists():
        return []
    rows = [line.split() for line in path.read_text().splitlines()]
    return [(r[0], r[1], int(r[2]), float(r[3])) for r in rows]


def gone(pid: int) -> bool:
    try:
        return psutil.Process(pid).status() == psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return True


@pytest.fixture
def real(tmp_path):
    """A Supervisor over real processes for the given {id: script body}."""

    def build(bodies: dict[str, str], connections: dict | None = None, **kw) -> Supervisor:
        services = {cid: {"run": write_script(tmp_path, cid, body)} for cid, body in bodies.items()}
        return Supervisor(make_model(services, connections, **kw), tmp_path / "logs", grace_s=0.05)

    return build


# -- real processes: stopping ------------------------------------------------------------


def test_stop_obedient_service_costs_only_its_own_exit_time(real, tmp_path, caplog):
    caplog.set_level(logging.INFO, logger="candiag.supervisor")
    sup = real({"A": OBEDIENT}, delays=(5.0, 5.0))
    started = sup.start("A", ready=ready_file(tmp_path, "A"))
    assert sup.is_running("A") and sup.pid("A") == started.pid
    assert sup.state("A") is ServiceState.RUNNING
    t0 = time.monotonic()
    result = sup.stop("A")
    took = time.monotonic() - t0
    assert took < 0.5, took
    assert [name for name, _ in result.signals] == ["SIGINT"]
    assert result.escalated_to is None and result.exit_code == 0
    assert gone(started.pid) and not sup.is_running("A")
    assert sup.state("A") is ServiceState.STOPPED
    assert f"spawned: service=A pid={started.pid}" in caplog.messages
    assert any(m.startswith("stopped: service=A signal=SIGINT after_ms=") for m in caplog.messages)


def test_stop_escalates_to_sigterm_after_first_delay(real, tmp_path):
    sup = real({"A": IGNORES_INT}, delays=(0.3, 5.0))
    sup.start("A", ready=ready_file(tmp_path, "A"))
    result = sup.stop("A")
    assert [name for name, _ in result.signals] == ["SIGINT", "SIGTERM"]
    assert result.signals[1][1] == pytest.approx(0.3, abs=0.05)
    assert result.escalated_to == "SIGTERM" and result.exit_code == -15
    assert result.duration_s < 1.0


def test_stop_escalates_to_sigkill_after_both_delays(real, tmp_path):
    sup = real({"A": IGNORES_BOTH}, delays=(0.2, 0.2))
    sup.start("A", ready=ready_file(tmp_path, "A"))
    result = sup.stop("A")
    assert [name for name, _ in result.signals] == ["SIGINT", "SIGTERM", "SIGKILL"]
    assert result.signals[2][1] == pytest.approx(0.4, abs=0.06)
    assert result.escalated_to == "SIGKILL" and result.exit_code == -9


def test_stop_signals_the_whole_group_and_waits_for_the_child(real, tmp_path):
    sup = real({"A": WITH_CHILD}, delays=(0.2, 5.0))
    sup.start("A", ready=ready_file(tmp_path, "A"))
    child = int((tmp_path / "child.pid").read_text())
    assert not gone(child)
    result = sup.stop("A")
    # the parent left at SIGINT, the child (same group) only at SIGTERM
    assert [name for name, _ in result.signals] == ["SIGINT", "SIGTERM"]
    assert gone(child)


def test_stop_of_a_stopped_service_sends_nothing(real):
    sup = real({"A": OBEDIENT})
    result = sup.stop("A")
    assert result.already_stopped and result.signals == ()


# -- real processes: starting ----------------------------------------------------------


def test_failed_start_names_the_exit_code_and_the_log(real):
    sup = real({"A": FAILS})
    with pytest.raises(StartError) as err:
        sup.start("A", ready=lambda: False)  # never ready: only its exit ends the start
    assert err.value.exit_code == 3
    assert "exit code 3" in str(err.value)
    assert "boom: missing config /etc/robot.yaml" in err.value.log_tail
    assert sup.state("A") is ServiceState.FATAL and not sup.is_running("A")


def test_start_waits_for_the_ready_check(real, tmp_path):
    body = "time.sleep(0.3)\n" + OBEDIENT
    sup = real({"A": body})
    result = sup.start("A", ready=ready_file(tmp_path, "A"))
    assert result.by == "ready" and result.duration_s >= 0.3
    sup.stop("A")


def test_start_not_ready_in_time_fails_and_leaves_nothing(real):
    sup = real({"A": OBEDIENT}, start_timeout_s=0.3)
    with pytest.raises(StartError, match="not ready within 0.3 s"):
        sup.start("A", ready=lambda: False)
    assert not sup.is_running("A")


def test_start_with_grace_and_log_file(tmp_path):
    argv = write_script(tmp_path, "A", OBEDIENT)
    model = make_model({"A": {"run": argv, "cwd": str(tmp_path), "env": {"CANDIAG_X": "42"}}})
    sup = Supervisor(model, tmp_path / "logs", grace_s=0.2)
    result = sup.start("A")
    assert result.by == "grace" and 0.2 <= result.duration_s < 1.0
    sup.stop("A")
    sup.start("A", ready=ready_file(tmp_path, "A"))
    sup.stop("A")
    log = (tmp_path / "logs" / "A.log").read_text().splitlines()
    assert [line.split(" ", 2)[2] for line in log if line.startswith("--- ")] == [
        f"start: service=A argv={argv}"] * 2
    assert f"hello from A cwd={tmp_path} X=42" in log


def test_start_of_a_running_service_spawns_nothing(real, tmp_path):
    sup = real({"A": OBEDIENT})
    first = sup.start("A", ready=ready_file(tmp_path, "A"))
    again = sup.start("A")
    assert again.by == "already running" and again.pid == first.pid
    sup.stop("A")


def test_exit_is_noticed(real, tmp_path, caplog):
    caplog.set_level(logging.INFO, logger="candiag.supervisor")
    sup = real({"A": OBEDIENT})
    pid = sup.start("A", ready=ready_file(tmp_path, "A")).pid
    os.kill(pid, 15)
    deadline = time.monotonic() + 2
    while sup.is_running("A") and time.monotonic() < deadline:
        time.sleep(0.01)
    assert sup.state("A") is ServiceState.EXITED
    assert f"exited: service=A pid={pid} code=-15 expected=no" in caplog.messages


def test_service_restarted_outside_candiag_is_found_by_cmdline(real, tmp_path):
    sup = real({"A": OBEDIENT})
    argv = [PY, str(tmp_path / "A.py")]
    check = ready_file(tmp_path, "A")
    outside = subprocess.Popen(argv, start_new_session=True, stdout=subprocess.DEVNULL)
    try:
        while not check():
            time.sleep(0.01)
        assert sup.pid("A") == outside.pid
        result = sup.stop("A")
        assert [name for name, _ in result.signals] == ["SIGINT"]
        assert outside.wait(timeout=2) == 0
    finally:
        outside.kill()
        outside.wait()
    assert not sup.is_running("A")


# -- real processes: plans -----------------------------------------------------------


def test_execute_stops_and_starts_in_plan_order(real, tmp_path):
    sup = real({"A": OBEDIENT, "B": OBEDIENT},
               connections={"AB": {"type": "call", "from": "A", "to": ["B"]}})
    old = {cid: sup.start(cid, ready=ready_file(tmp_path, cid)).pid for cid in ("A", "B")}
    plan = [PlanStep("stop", "B"), PlanStep("stop", "A"), PlanStep("start", "A"),
            PlanStep("start", "B")]
    result = sup.execute(plan, ready=lambda cid: ready_file(tmp_path, cid))
    assert result.ok and result.not_started == ()
    assert [(s.action, s.component) for s in result.steps] == [
        ("stop", "B"), ("stop", "A"), ("start", "A"), ("start", "B")]
    starts = [s.started_at for s in result.steps]
    assert starts == sorted(starts)
    for earlier, later in zip(result.steps, result.steps[1:]):
        assert earlier.started_at + earlier.duration_s <= later.started_at
    new = {cid: sup.pid(cid) for cid in ("A", "B")}
    assert all(new[c] != old[c] and gone(old[c]) for c in old)
    events = [(name, event, pid) for name, event, pid, _ in journal(tmp_path)][2:]
    assert events == [("B", "stop", old["B"]), ("A", "stop", old["A"]),
                      ("A", "start", new["A"]), ("B", "start", new["B"])]
    assert list(sup.stop_all()) == ["B", "A"]  # dependents first
    assert not sup.is_running("A") and not sup.is_running("B")


def test_execute_failing_start_still_starts_the_rest(real, tmp_path):
    sup = real({"A": FLAKY, "B": OBEDIENT})
    for cid in ("A", "B"):
        sup.start(cid, ready=ready_file(tmp_path, cid))
    (tmp_path / "A.fail").touch()
    plan = [PlanStep("stop", "B"), PlanStep("stop", "A"), PlanStep("start", "A"),
            PlanStep("start", "B")]
    result = sup.execute(plan, ready=lambda cid: ready_file(tmp_path, cid))
    assert not result.ok and result.not_started == ("A",)
    [failed] = result.failed
    assert (failed.action, failed.component) == ("start", "A")
    assert "exit code 3" in failed.error and "refusing to start" in failed.error
    assert sup.is_running("B") and not sup.is_running("A")
    sup.stop_all()


# -- the recording fake: exact effects, fake clock ---------------------------------------


def fake_supervisor(services: dict[str, dict], effects: RecordingEffects, **kw) -> Supervisor:
    return Supervisor(make_model(services, **kw), "/logs", effects, grace_s=0.1)


def test_escalation_timing_and_exact_signals_with_paper_delays():
    fx = RecordingEffects()
    fx.add_behaviour(FakeBehaviour(exits_on={}))
    sup = fake_supervisor({"Motion": {"run": ["motion", "--fast"], "env": {"A": "1"}}}, fx,
                          delays=(5.0, 5.0))
    pid = sup.start("Motion").pid
    result = sup.stop("Motion")
    assert fx.calls == [
        ("spawn", ("motion", "--fast"), None, {"A": "1"}, "/logs/Motion.log"),
        ("write", "/logs/Motion.launched"),
        ("killpg", pid, "SIGINT"), ("killpg", pid, "SIGTERM"), ("killpg", pid, "SIGKILL"),
    ]
    assert [n for n, _ in result.signals] == ["SIGINT", "SIGTERM", "SIGKILL"]
    assert [t for _, t in result.signals] == pytest.approx([0.0, 5.0, 10.0], abs=1e-6)
    assert result.escalated_to == "SIGKILL"


def test_obedient_stop_polls_finely():
    fx = RecordingEffects()
    fx.add_behaviour(FakeBehaviour(exits_on={"SIGINT": 0.05}))
    sup = fake_supervisor({"Motion": {"run": ["motion"]}}, fx, delays=(5.0, 5.0))
    sup.start("Motion")
    result = sup.stop("Motion")
    assert [n for n, _ in result.signals] == ["SIGINT"]
    assert 0.05 - 1e-9 <= result.duration_s < 0.075  # polled at a few ms


def test_survivor_of_sigkill_is_a_stop_error_and_fatal(caplog):
    fx = RecordingEffects()
    fx.add_behaviour(FakeBehaviour(exits_on={}, survives_kill=True))
    sup = fake_supervisor({"Motion": {"run": ["motion"]}}, fx, delays=(1.0, 1.0))
    pid = sup.start("Motion").pid
    with pytest.raises(StopError, match="gave up: service=Motion") as err:
        sup.stop("Motion")
    assert err.value.result.gave_up
    assert sup.state("Motion") is ServiceState.FATAL
    assert any(m.startswith(f"gave up: service=Motion pgid={pid}") for m in caplog.messages)


def test_exit_during_start_with_fake():
    fx = RecordingEffects()
    fx.add_behaviour(FakeBehaviour(exits_after=0.02, exit_code=3, output=("no config",)))
    sup = fake_supervisor({"Motion": {"run": ["motion"]}}, fx)
    with pytest.raises(StartError) as err:
        sup.start("Motion")
    assert err.value.exit_code == 3 and err.value.log_tail == ("no config",)
    assert fx.signals() == []


def test_failed_stop_in_a_plan_skips_later_stops_and_restarts_what_was_stopped():
    fx = RecordingEffects()
    fx.add_behaviour(FakeBehaviour(), FakeBehaviour(exits_on={}, survives_kill=True),
                     FakeBehaviour())
    sup = fake_supervisor({"C": {"run": ["c"]}, "B": {"run": ["b"]}, "A": {"run": ["a"]}}, fx)
    pids = {cid: sup.start(cid).pid for cid in ("C", "B", "A")}
    plan = [PlanStep("stop", "C"), PlanStep("stop", "B"), PlanStep("stop", "A"),
            PlanStep("start", "A"), PlanStep("start", "B"), PlanStep("start", "C")]
    result = sup.execute(plan)
    summary = [(s.action, s.component, s.ok, s.skipped, s.recovery) for s in result.steps]
    assert summary == [
        ("stop", "C", True, False, False), ("stop", "B", False, False, False),
        ("stop", "A", False, True, False), ("start", "A", False, True, False),
        ("start", "B", False, True, False), ("start", "C", True, False, False),
    ]
    assert not fx.alive(pids["C"]) and sup.is_running("C") and sup.is_running("A")
    assert ("killpg", pids["A"], "SIGINT") not in fx.calls


def test_plan_recovery_starts_what_a_plan_forgot_and_other_actions_go_to_executors():
    fx = RecordingEffects()
    sup = fake_supervisor({"A": {"run": ["a"]}}, fx)
    sup.start("A")
    done = []
    sup.executors["reinit"] = lambda step: done.append(step.component)
    result = sup.execute([PlanStep("stop", "A"), PlanStep("reinit", "drive"),
                          PlanStep("reopen", "can0")])
    assert [(s.action, s.component, s.ok, s.recovery) for s in result.steps] == [
        ("stop", "A", True, False), ("reinit", "drive", True, False),
        ("reopen", "can0", False, False), ("start", "A", True, True)]
    assert result.steps[2].error == "no executor: action=reopen component=can0"
    assert done == ["drive"] and sup.is_running("A") and result.not_started == ()


def test_plan_from_the_repair_planner_is_accepted():
    from candiag.repair import plan_repair

    fx = RecordingEffects()
    sup = fake_supervisor({"A": {"run": ["a"]}, "B": {"run": ["b"]}}, fx,
                          connections={"AB": {"type": "call", "from": "A", "to": ["B"]}})
    sup.start("A")
    sup.start("B")
    result = sup.execute(plan_repair(sup.model, ["A"]))
    assert [(s.action, s.component) for s in result.steps] == [
        ("stop", "B"), ("stop", "A"), ("start", "A"), ("start", "B")]
    assert result.ok


# -- observe: found, never signalled ---------------------------------------------------


def test_observe_only_service_is_never_signalled():
    fx = RecordingEffects()
    pid = fx.add_process(["/usr/bin/laserd", "--port", "7"])
    sup = fake_supervisor({"Laser": {"backend": "observe", "match": "laserd --port"}}, fx)
    assert sup.pid("Laser") == pid and sup.state("Laser") is ServiceState.RUNNING
    with pytest.raises(NotRestartableError):
        sup.stop("Laser")
    result = sup.execute([PlanStep("stop", "Laser"), PlanStep("start", "Laser")])
    assert not result.ok
    assert sup.stop_all() == {}
    assert fx.signals() == [] and sup.is_running("Laser")
    fx.end_process(pid)
    assert sup.state("Laser") is ServiceState.EXITED


def test_observe_by_pid_file():
    fx = RecordingEffects()
    pid = fx.add_process(["vision"])
    fx.files["/run/vision.pid"] = f"{pid}\n"
    sup = fake_supervisor({"Vision": {"backend": "observe", "pid_file": "/run/vision.pid"}}, fx)
    assert sup.pid("Vision") == pid
    fx.files["/run/vision.pid"] = "garbage"
    assert sup.pid("Vision") is None


def test_find_process_prefers_the_parent_and_matches_argv():
    procs = [ProcInfo(10, 1, "python3", ("/usr/bin/python3", "svc.py")),
             ProcInfo(11, 10, "python3", ("/usr/bin/python3", "svc.py")),
             ProcInfo(12, 1, "svc.py", ("/usr/bin/python3", "./svc.py"))]
    assert find_process(procs, argv=["python3", "svc.py"]).pid == 10
    assert find_process(procs, argv=["./svc.py"]).pid == 12
    assert find_process(procs, match="svc.py").pid == 10
    assert find_process(procs, name="nothing") is None


def test_a_program_given_by_its_path_is_that_program_only():
    """Another virtualenv's python running the same module is another
    service (two checkouts' test robots on one machine adopted each other's)."""
    procs = [ProcInfo(20, 1, "python", ("/srv/a/.venv/bin/python", "-m", "robot", "motion")),
             ProcInfo(21, 1, "python", ("/srv/b/.venv/bin/python", "-m", "robot", "motion"))]
    assert find_process(procs, argv=["/srv/b/.venv/bin/python", "-m", "robot", "motion"]).pid == 21
    assert find_process(procs, argv=["/usr/bin/python", "-m", "robot", "motion"]) is None
    assert find_process(procs, argv=["python", "-m", "robot", "motion"]).pid == 20  # by name: any


def test_what_an_agent_launched_is_adopted_by_the_next_whatever_its_user_now():
    """A daemon that drops root (mosquitto runs as ``mosquitto``) is still
    the one the last agent launched: the record of the launch (pid and start
    time, in the log directory) says so, and says nothing of another
    process given its pid later or of a supervisor with another log
    directory (an agent of another checkout)."""
    fx = RecordingEffects()
    services = {"mqtt": {"run": ["/usr/sbin/mosquitto", "-c", "/etc/m.conf"]}}
    pid = fake_supervisor(services, fx).start("mqtt").pid
    assert fx.files["/logs/mqtt.launched"] == f"{pid} {fx.started(pid)}\n"
    fx.set_user(pid, 102)  # the agent, SIGKILLed, leaves it running as mosquitto
    again = fake_supervisor(services, fx)
    assert again.pid("mqtt") == pid and again.start("mqtt").by == "already running"
    assert [c[0] for c in fx.calls].count("spawn") == 1
    other = Supervisor(make_model(services), "/elsewhere/logs", fx, grace_s=0.1)
    assert other.pid("mqtt") is None  # the user rule holds where nothing was launched
    record = fx.files["/logs/mqtt.launched"]
    for torn in ("", f"{pid}", "garbage 12", f"{pid} {fx.started(pid)} 7"):
        fx.files["/logs/mqtt.launched"] = torn  # an agent died writing it
        assert fake_supervisor(services, fx).pid("mqtt") is None
    fx.files["/logs/mqtt.launched"] = record
    fx.end_process(pid)
    fx.sleep(60.0)
    fx.add_process(["/usr/sbin/mosquitto", "-c", "/etc/m.conf"], pid=pid, uid=102)
    assert fake_supervisor(services, fx).pid("mqtt") is None  # its pid, a later process


# -- systemd against the fake ------------------------------------------------------------


def test_systemd_backend_sends_exact_argv():
    fx = RecordingEffects()
    unit_pid = fx.add_process(["/usr/bin/motion"])
    show = ("systemctl", "show", "-p", "MainPID", "motion.service")
    fx.script_run(show, RunResult(0, "MainPID=0\n"), RunResult(0, "MainPID=0\n"),
                  RunResult(0, f"MainPID={unit_pid}\n"))
    sup = fake_supervisor({"Motion": {"unit": "motion.service"}}, fx, delays=(5.0, 5.0))
    started = sup.start("Motion")
    assert started.pid == unit_pid and started.by == "grace"
    stopped = sup.stop("Motion")
    assert stopped.via == "systemctl"
    runs = [c[1] for c in fx.calls]
    collapsed = [argv for i, argv in enumerate(runs) if i == 0 or runs[i - 1] != argv]
    assert collapsed == [show, ("systemctl", "start", "motion.service"), show,
                         ("systemctl", "stop", "motion.service")]
    assert fx.signals() == []


def test_systemd_failure_is_reported_with_stderr():
    fx = RecordingEffects()
    fx.script_run(("systemctl", "start", "motion.service"),
                  RunResult(5, "", "Unit motion.service not found.\n"))
    sup = fake_supervisor({"Motion": {"unit": "motion.service"}}, fx)
    with pytest.raises(StartError, match="Unit motion.service not found"):
        sup.start("Motion")
    assert sup.state("Motion") is ServiceState.FATAL


# -- structure -------------------------------------------------------------------------


def test_state_machine_refuses_unknown_transitions():
    life = Lifecycle("A")
    life.to(ServiceState.STARTING)
    with pytest.raises(SupervisorError, match="bad transition: service=A from=STARTING to=STOPPED"):
        life.to(ServiceState.STOPPED)
    assert set(TRANSITIONS) == set(ServiceState)


def test_unknown_service_lists_the_known_ones():
    sup = fake_supervisor({"A": {"run": ["a"]}}, RecordingEffects())
    with pytest.raises(SupervisorError, match=r"unknown service: Z \(known: A\)"):
        sup.stop("Z")


def test_only_os_effects_touches_the_os():
    package = Path(__file__).resolve().parents[1] / "candiag" / "supervisor"
    forbidden = {"os", "subprocess", "signal", "psutil", "time", "shutil"}
    for name in ["__init__.py", *(f"{m.rsplit('.', 1)[1]}.py" for m, _ in BACKENDS.values())]:
        tree = ast.parse((package / name).read_text())
        imported = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                imported.update(alias.name.split(".")[0] for alias in node.names)
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                imported.add(node.module.split(".")[0])
        assert not imported & forbidden, (name, imported & forbidden)
