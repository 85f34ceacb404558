"""Detection, diagnosis and recovery of the live demo's faults, and what the
agent costs while the robot runs fault-free.

1. N runs of the demo's mission (``candiag demo --json``: the emulated
   robot of models/robot.yaml, its agent, each fault pulled in turn). Each
   run is a fresh process that calls the demo's own loop
   (:func:`candiag.demo.run.run_demo`) with the timeline recording every
   agent event, so that each fault's figures come with the event log that
   explains them. Per fault: correct k/N (the demo's verdict: the first
   diagnosis is the expected component and the robot recovered), the
   paper's restart set k/N, and p50/max of

   - detect ms (fault to the first observer violation) against the window
     of that observer + 50 ms (``Observer.window_ms``; for ``alive`` and
     ``threads``, whose window is 0, the agent's 100 ms process sample
     period);
   - diagnosis ms (fault to the first diagnosis) and, from the event log,
     the diagnosis latency after the last observer change before it,
     against the settle time + 10 ms;
   - recover ms (fault to every observer ok again) against the goals:
     killed WorldModel <= 2 s, deadlocked Motion <= 3 s, deadlocked CAN
     <= 4 s, silent drive node <= 2 s (no goal for the others).

2. The robot fault-free for ``--idle-s`` seconds (default 20): the CPU in
   % of one core and the resident memory of the process that hosts the
   agent, sampled with psutil. That process is the demo's
   (:class:`candiag.demo.robot.DemoRobot`): besides the agent it holds the
   demo's few objects (the broker's config, an idle emulator pipe); the
   nodes' emulator, the services and the broker are processes of their
   own and not counted. The agent's threads are also summed on their own.
   Twice: without metrics, and with the metrics endpoint on and scraped
   every 5 s by a process of its own (not counted), which times each scrape
   (HTTP request to the last byte). Goals: <= 1 % CPU (the paper's figure),
   < 40 MB RSS, < 5 ms a scrape.

Every run is its own ``unshare --net --pid --fork --mount-proc``: the bus
(python-can udp_multicast on loopback) and the broker exist only there, and
the agent sees only its own robot's processes (it finds services by command
line: another robot on the machine would be adopted). Needs root.

Usage: sudo python benchmarks/recovery.py [--runs N] [--faults a,b] [--idle-s S] [--json]
(``--json``: one object per line, one per fault, then one for the agent).
"""

from __future__ import annotations

import argparse
import io
import json
import math
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

#: Recovery goals (ms) by fault.
RECOVER_GOAL_MS = {"kill-worldmodel": 2000, "deadlock-motion": 3000, "deadlock-can": 4000,
                   "silence-drive": 2000}
#: The paper's restart sets (and the bus-level faults': the node or the broker alone).
RESTARTED = {
    "kill-worldmodel": ["WorldModel"],
    "deadlock-motion": ["BehaviorEngine", "Motion"],
    "deadlock-can": ["BehaviorEngine", "CAN", "Motion", "Sonar"],
    "silence-drive": ["drive"], "preop-sonar": ["sonar"], "emcy-drive": ["drive"],
    "stop-broker": ["mqtt"],
}
DETECT_SLACK_MS, DIAGNOSIS_SLACK_MS = 50.0, 10.0
#: The agent samples processes every 200 ms (Agent.sample_s): the window of
#: observers that only see samples (a process's end wakes it at once).
SAMPLE_MS = 200.0
CPU_GOAL_PERCENT, RSS_GOAL_MB, SCRAPE_GOAL_MS = 1.0, 40.0, 5.0
SCRAPE_EVERY_S = 5.0
#: the scraper, a process of its own in the namespace: times each scrape
SCRAPER = """
import json, sys, time, urllib.request
url, every, n = sys.argv[1], float(sys.argv[2]), int(sys.argv[3])
times = []
for _ in range(n):
    time.sleep(every)
    t0 = time.perf_counter()
    with urllib.request.urlopen(url, timeout=10) as answer:
        size = len(answer.read())
    times.append((time.perf_counter() - t0) * 1e3)
print(json.dumps({"scrape_ms": times, "bytes": size}))
"""
RUN_TIMEOUT_S = 300
CHANGES = ("violated", "ok", "unknown")


# -- inside the namespace ----------------------------------------------------------
def _bus():
    from candiag.demo import environment

    environment.setup_loopback()
    bus = environment.choose()
    if bus is None:
        raise SystemExit("error: no bus in the namespace")
    return bus


def _window_ms(model, observer: str) -> float:
    spec = model.observers[observer]
    if spec.window_ms == 0 and spec.type.value in ("alive", "threads"):
        return SAMPLE_MS
    return spec.window_ms


def _explain(model, settle_ms: float, row: dict, events: list[dict]) -> dict:
    """A demo row with what the event log says about it."""
    violated = [e for e in events if e["event"] == "violated"]
    first = min(violated, key=lambda e: e.get("at", e["t"])) if violated else None
    diagnosis = next((e for e in events if e["event"] == "diagnosis" and e.get("components")), None)
    out = dict(row)
    if first is not None:
        window = _window_ms(model, first["observer"])
        out.update(detect_observer=first["observer"], detect_window_ms=window,
                   detect_goal_ms=window + DETECT_SLACK_MS)
        if "at" in first:  # when the agent logged it, after the violation's own time
            out["noticed_ms"] = round((first["t"] - first["at"]) * 1e3, 1)
    if diagnosis is not None:
        changes = [e.get("at", e["t"]) for e in events
                   if e["event"] in CHANGES and e.get("at", e["t"]) <= diagnosis["t"]]
        if changes:
            out["after_last_change_ms"] = round((diagnosis["t"] - max(changes)) * 1e3, 1)
    out["settle_ms"] = settle_ms
    out["diagnosis_goal_ms"] = settle_ms + DIAGNOSIS_SLACK_MS
    return out


def child_run(faults: list[str]) -> int:
    """One demo mission; prints one JSON object: the rows, explained."""
    from candiag.demo import run as demo_run
    from candiag.demo.robot import FAULTS, ROBOT_YAML
    from candiag.model import load_model

    timelines: list = []

    class Recording(demo_run.Timeline):
        """The demo's timeline, keeping the fault marks too."""

        def __init__(self, out) -> None:
            super().__init__(out)
            self.marks: list[float] = []
            timelines.append(self)

        def mark(self, t0: float, text: str) -> None:
            self.marks.append(t0)
            super().mark(t0, text)

    demo_run.Timeline = Recording  # run_demo builds its own: record through it
    names = faults or [f.name for f in FAULTS]
    out = io.StringIO()
    code = demo_run.run_demo(_bus(), names, as_json=True, keep_running=False, out=out)
    rows = json.loads(out.getvalue()) if out.getvalue().strip() else []
    model = load_model(ROBOT_YAML)
    settle_ms = model.derived_settle_ms()
    explained = []
    if timelines:
        timeline = timelines[0]
        marks = timeline.marks + [float("inf")]
        for i, row in enumerate(rows):
            events = [e for e in timeline.events if marks[i] <= e["t"] < marks[i + 1]]
            explained.append(_explain(model, settle_ms, row, events))
    print(json.dumps({"exit": code, "rows": explained}))
    return 0


def child_idle(seconds: float, metrics: bool = False) -> int:
    """The robot fault-free for ``seconds``: the agent's CPU and memory
    (with ``metrics``: the endpoint on and scraped every 5 s)."""
    import psutil

    from candiag.demo.robot import DemoRobot, wait_for

    workdir = Path(tempfile.mkdtemp(prefix="candiag-bench-"))
    robot = DemoRobot(_bus(), workdir, lambda record: None,
                      metrics=("127.0.0.1", 0) if metrics else None)
    me = psutil.Process()
    scraper = None
    try:
        robot.start()
        if not wait_for(robot.healthy, 60, 0.1):
            raise SystemExit("error: the robot did not come up healthy")
        time.sleep(2.0)  # past the start-up
        if metrics:
            url = f"http://127.0.0.1:{robot.agent.metrics.port}/metrics"
            scraper = subprocess.Popen(
                [sys.executable, "-c", SCRAPER, url, str(SCRAPE_EVERY_S),
                 str(max(1, int(seconds // SCRAPE_EVERY_S)))], stdout=subprocess.PIPE, text=True)
        main_tid = threading.main_thread().native_id

        def agent_cpu() -> float:  # every thread but this benchmark's main thread
            return sum(t.user_time + t.system_time for t in me.threads() if t.id != main_tid)

        def by_thread() -> dict[str, float]:
            names = {t.native_id: t.name for t in threading.enumerate()}
            return {names.get(t.id, str(t.id)): t.user_time + t.system_time for t in me.threads()
                    if t.id != main_tid}

        t0, cpu0, agent0, threads0 = time.monotonic(), me.cpu_times(), agent_cpu(), by_thread()
        wakes0 = wake_ups(main_tid)
        rss = []
        per_s = []
        last_t, last_cpu = t0, sum(cpu0[:2])
        while time.monotonic() - t0 < seconds:
            time.sleep(1.0)
            now, cpu = time.monotonic(), me.cpu_times()
            rss.append(me.memory_info().rss / 2**20)
            per_s.append(100 * (cpu.user + cpu.system - last_cpu) / (now - last_t))
            last_t, last_cpu = now, cpu.user + cpu.system
        wall = time.monotonic() - t0
        cpu1 = me.cpu_times()
        result = {
            "seconds": round(wall, 1),
            "healthy_at_end": robot.healthy(),
            "cpu_percent": round(100 * (cpu1.user + cpu1.system - cpu0.user - cpu0.system) / wall, 2),
            "cpu_percent_max_1s": round(max(per_s), 2),
            "agent_threads_cpu_percent": round(100 * (agent_cpu() - agent0) / wall, 2),
            "by_thread_cpu_percent": {name: round(100 * (cpu - threads0.get(name, 0.0)) / wall, 2)
                                      for name, cpu in by_thread().items()},
            "by_thread_wake_ups_per_s": {name: round((n - wakes0.get(name, 0)) / wall, 1)
                                         for name, n in wake_ups(main_tid).items()},
            "bare_wake_up_us": bare_wake_up_us(),
            "python_ns_per_step": python_speed_ns(),
            "rss_mb": round(rss[-1], 1), "rss_mb_max": round(max(rss), 1),
            "uss_mb": round(me.memory_full_info().uss / 2**20, 1),
            "threads": me.num_threads(),
            "metrics": metrics,
            # how the MQTT tap stamps its batches: the kernel's arrivals, or looks
            "tap_stamped_by": sorted({str(t.stamped_by) for t in robot.agent.taps.values()}),
        }
        if scraper is not None:
            out, _ = scraper.communicate(timeout=60)
            scrapes = json.loads(out)
            result.update(scrapes=len(scrapes["scrape_ms"]), scrape_bytes=scrapes["bytes"],
                          scrape_ms_p50=round(statistics.median(scrapes["scrape_ms"]), 2),
                          scrape_ms_max=round(max(scrapes["scrape_ms"]), 2))
    finally:
        if scraper is not None and scraper.poll() is None:
            scraper.kill()
            scraper.wait()
        robot.close()
        shutil.rmtree(workdir, ignore_errors=True)
    print(json.dumps(result))
    return 0


def wake_ups(skip_tid: int) -> dict[str, int]:
    """Each thread's voluntary context switches so far (/proc: a sleep it
    woke from, or a lock it waited for), by thread name."""
    names = {t.native_id: t.name for t in threading.enumerate()}
    out = {}
    for task in Path("/proc/self/task").iterdir():
        tid = int(task.name)
        if tid == skip_tid:
            continue
        try:
            status = (task / "status").read_text()
        except OSError:
            continue
        for line in status.splitlines():
            if line.startswith("voluntary_ctxt_switches:"):
                out[names.get(tid, str(tid))] = int(line.split()[1])
    return out


def bare_wake_up_us(seconds: float = 2.0, period_s: float = 0.05) -> float:
    """What one wake-up of a thread that does nothing costs on this
    machine (µs of its CPU): a poll(2) with a timeout, 20 a second, as the
    agent's readers sleep. Wake-ups, not work, set the floor of an idle
    agent's CPU, and their price differs from one VM to the next."""
    import select

    r, w = os.pipe()
    poller = select.poll()
    poller.register(r, select.POLLIN)
    result: list[float] = []

    def loop() -> None:
        n, c0, end = 0, time.thread_time(), time.monotonic() + seconds
        while time.monotonic() < end:
            poller.poll(period_s * 1e3)
            n += 1
        result.append((time.thread_time() - c0) * 1e6 / n)

    thread = threading.Thread(target=loop)
    thread.start()
    thread.join()
    os.close(r)
    os.close(w)
    return round(result[0], 1)


def python_speed_ns(steps: int = 200_000) -> float:
    """How fast this machine runs Python now: ns of CPU a step of a small
    warm loop (a dict lookup, an attribute, an addition), the best of five.
    The VM's speed moves with its host's load (1.7x between two hours of
    one day here): the agent's CPU share moves with it, and this says by
    how much."""
    class Holder:
        x = 1

    table = {i: i for i in range(64)}
    holder = Holder()

    def loop() -> int:
        total = 0
        for i in range(steps):
            total += table.get(i & 63, 0) + holder.x
        return total

    best = math.inf
    for _ in range(5):
        t0 = time.thread_time()
        loop()
        best = min(best, time.thread_time() - t0)
    return round(best / steps * 1e9, 1)


# -- outside -----------------------------------------------------------------------------
def in_namespace(args: list[str], timeout: float,
                 script: Path = Path(__file__)) -> tuple[dict | None, str]:
    """``script`` (default: this one) with ``args`` as PID 1 of private
    network, PID and mount namespaces; its JSON answer (the last line
    that is a JSON object; None if it failed) and its stderr."""
    from candiag.demo import environment

    tmp = tempfile.mkdtemp(prefix="cdr-")  # the demo's control socket and work folder
    env = dict(os.environ, CANDIAG_DEMO_NETNS="1", TMPDIR=tmp)
    cmd = [*environment.UNSHARE, sys.executable, str(script.resolve()), *args]
    try:  # SIGTERM, SIGHUP or the death of this script end the child as SIGINT does
        proc = environment.run_child(cmd, cwd=ROOT, env=env, capture=True, timeout=timeout)
    except subprocess.TimeoutExpired as exc:
        return None, f"timed out after {timeout:g} s\n{exc.stderr or ''}"
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    lines = [line for line in proc.stdout.splitlines() if line.startswith("{")]
    if proc.returncode != 0 or not lines:
        return None, f"exit {proc.returncode}\n{proc.stderr}"
    return json.loads(lines[-1]), proc.stderr


def _pct(values: list[float]) -> tuple[float | None, float | None]:
    return (statistics.median(values), max(values)) if values else (None, None)


def summarize(name: str, rows: list[dict], runs: int) -> dict:
    def col(key: str) -> list[float]:
        return [r[key] for r in rows if isinstance(r.get(key), (int, float))]

    out: dict = {"fault": name, "runs": runs,
                 "correct": sum(bool(r.get("correct")) for r in rows),
                 "restarted_as_paper": sum(r.get("restarted") == RESTARTED.get(name) for r in rows),
                 "restarted_seen": sorted({",".join(r.get("restarted") or []) or "-" for r in rows}),
                 "repairs_max": max((r.get("repairs", 0) for r in rows), default=0)}
    for key in ("detect_ms", "noticed_ms", "diagnosis_ms", "after_last_change_ms", "recover_ms"):
        p50, top = _pct(col(key))
        out[key] = {"p50": p50, "max": top, "n": len(col(key))}
    detect_goals = col("detect_goal_ms")
    out["detect_goal_ms"] = max(detect_goals) if detect_goals else None
    out["detect_observers"] = sorted({r["detect_observer"] for r in rows if "detect_observer" in r})
    out["detect_met"] = sum(1 for r in rows if isinstance(r.get("detect_ms"), (int, float))
                            and r["detect_ms"] <= r.get("detect_goal_ms", float("inf")))
    goals = col("diagnosis_goal_ms")
    out["diagnosis_goal_ms"] = goals[0] if goals else None
    out["diagnosis_met"] = sum(1 for r in rows if isinstance(r.get("after_last_change_ms"), (int, float))
                               and r["after_last_change_ms"] <= r["diagnosis_goal_ms"])
    goal = RECOVER_GOAL_MS.get(name)
    out["recover_goal_ms"] = goal
    out["recover_met"] = None if goal is None else sum(
        1 for r in rows if isinstance(r.get("recover_ms"), (int, float)) and r["recover_ms"] <= goal)
    return out


def _fmt(stat: dict) -> str:
    if stat["p50"] is None:
        return "-"
    return f"{stat['p50']:.0f}/{stat['max']:.0f}"


def print_table(summaries: list[dict], idles: list[dict], runs: int, failures: list[str]) -> None:
    if summaries:
        print_faults(summaries, runs)
    for failure in failures:
        print(f"run failed: {failure}")
    for idle in idles:
        print_idle(idle)


def print_faults(summaries: list[dict], runs: int) -> None:
    print(f"candiag demo faults, {runs} run(s) (p50/max ms; met: runs within the goal)\n")
    head = ("fault", "correct", "paper set", "detect", "goal", "met", "noticed", "diagnosis",
            "after last change", "goal", "met", "recover", "goal", "met")
    lines = [head]
    for s in summaries:
        n = s["runs"]
        lines.append((
            s["fault"], f"{s['correct']}/{n}", f"{s['restarted_as_paper']}/{n}",
            _fmt(s["detect_ms"]), "-" if s["detect_goal_ms"] is None else f"{s['detect_goal_ms']:.0f}",
            f"{s['detect_met']}/{n}", _fmt(s["noticed_ms"]), _fmt(s["diagnosis_ms"]),
            _fmt(s["after_last_change_ms"]),
            "-" if s["diagnosis_goal_ms"] is None else f"{s['diagnosis_goal_ms']:.0f}",
            f"{s['diagnosis_met']}/{n}", _fmt(s["recover_ms"]),
            "-" if s["recover_goal_ms"] is None else str(s["recover_goal_ms"]),
            "-" if s["recover_met"] is None else f"{s['recover_met']}/{n}"))
    widths = [max(len(str(line[i])) for line in lines) for i in range(len(head))]
    for i, line in enumerate(lines):
        print("  ".join(str(v).ljust(w) for v, w in zip(line, widths)).rstrip())
        if i == 0:
            print("  ".join("-" * w for w in widths))
    print("\nfirst detecting observers: " + "; ".join(
        f"{s['fault']}: {', '.join(s['detect_observers']) or '-'}" for s in summaries))
    odd = [f"{s['fault']}: {' | '.join(s['restarted_seen'])}" for s in summaries
           if s["restarted_as_paper"] < s["runs"]]
    if odd:
        print("restart sets seen where not always the paper's: " + "; ".join(odd))
    print(f"detect goal: the first violated observer's window + 50 ms (alive/threads: the "
          f"{SAMPLE_MS:.0f} ms sample period + 50 ms; a process's end wakes the agent at once); noticed: how long after that violation the agent logged it "
          "(its tick, and a reader's batch); diagnosis goal: settle time + 10 ms after the last "
          "observer change (from the event log)")


def print_idle(idle: dict) -> None:
    print(f"\nagent{' with metrics scraped every 5 s' if idle.get('metrics') else ', no metrics'}, "
          f"robot fault-free for {idle['seconds']:g} s (healthy at the end: "
          f"{'yes' if idle['healthy_at_end'] else 'NO'}): the demo process "
          f"{idle['cpu_percent']:.2f} % of one core (max over 1 s {idle['cpu_percent_max_1s']:.2f} %);"
          f" the agent's threads {idle['agent_threads_cpu_percent']:.2f} % (goal <= {CPU_GOAL_PERCENT:g} %:"
          f" {'met' if idle['agent_threads_cpu_percent'] <= CPU_GOAL_PERCENT else 'MISSED'}),"
          f" RSS {idle['rss_mb']:.1f} MB (max {idle['rss_mb_max']:.1f}; USS {idle['uss_mb']:.1f};"
          f" goal < {RSS_GOAL_MB:g} MB), {idle['threads']} threads")
    if idle.get("scrapes"):
        print(f"  scrapes: {idle['scrapes']}, {idle['scrape_bytes']} bytes, p50 "
              f"{idle['scrape_ms_p50']:.2f} ms, max {idle['scrape_ms_max']:.2f} ms "
              f"(goal < {SCRAPE_GOAL_MS:g} ms)")
    wakes = idle.get("by_thread_wake_ups_per_s", {})
    print("  by thread: " + ", ".join(
        f"{name} {cpu:.2f} % ({wakes.get(name, 0):g} wake-ups/s)" for name, cpu in
        sorted(idle["by_thread_cpu_percent"].items(), key=lambda kv: -kv[1])))
    if idle.get("bare_wake_up_us") is not None:
        total = sum(wakes.values())
        print(f"  a bare thread wake-up costs {idle['bare_wake_up_us']:.0f} us of CPU on this machine:"
              f" the agent's {total:.0f} wake-ups/s alone {total * idle['bare_wake_up_us'] / 1e4:.2f} %"
              " of a core")
    if idle.get("python_ns_per_step") is not None:
        print(f"  this machine runs a step of a warm Python loop in {idle['python_ns_per_step']:.1f} ns"
              " (the VM's speed now: the CPU share above moves with it)")
    if idle.get("tap_stamped_by"):
        print(f"  the MQTT tap's batches stamped by: {', '.join(idle['tap_stamped_by'])}")
    print("  (the process hosting the agent is the demo's: it also holds the demo's "
          "few objects; emulator, services and broker are other processes)")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=10, help="missions (default 10)")
    parser.add_argument("--faults", type=lambda s: [x for x in s.split(",") if x],
                        help="only these faults (comma separated; 'none': only the idle figures)")
    parser.add_argument("--idle-s", type=float, default=20.0,
                        help="seconds fault-free for CPU and memory (0: skip)")
    parser.add_argument("--json", action="store_true", help="one JSON object per line")
    parser.add_argument("--child-run", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--child-idle", type=float, help=argparse.SUPPRESS)
    parser.add_argument("--child-metrics", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()

    if args.child_run or args.child_idle is not None:
        from candiag.demo import environment

        environment.end_with_parent()
    if args.child_run:
        return child_run([f for f in (args.faults or []) if f != "none"])
    if args.child_idle is not None:
        return child_idle(args.child_idle, args.child_metrics)

    from candiag.demo.robot import FAULTS_BY_NAME

    faults = list(FAULTS_BY_NAME) if args.faults is None else [f for f in args.faults if f != "none"]
    unknown = [f for f in faults if f not in FAULTS_BY_NAME]
    if unknown:
        print(f"error: unknown fault {', '.join(unknown)}; known faults: "
              f"{', '.join(FAULTS_BY_NAME)}", file=sys.stderr)
        return 2
    if os.geteuid() != 0 or shutil.which("unshare") is None:
        print("error: needs root and unshare (private network and PID namespaces)", file=sys.stderr)
        return 2

    by_fault: dict[str, list[dict]] = {f: [] for f in faults}
    failures = []
    for i in range(args.runs if faults else 0):
        answer, err = in_namespace(["--child-run", "--faults", ",".join(faults)], RUN_TIMEOUT_S)
        if answer is None:
            failures.append(f"run {i + 1}: {err.strip().splitlines()[-1] if err.strip() else '?'}")
            continue
        for row in answer["rows"]:
            by_fault[row["fault"]].append(row)
        if not args.json:
            good = sum(r["correct"] for r in answer["rows"])
            print(f"run {i + 1}/{args.runs}: {good} of {len(answer['rows'])} correct", file=sys.stderr)
    summaries = [summarize(f, rows, args.runs) for f, rows in by_fault.items()] if faults else []
    idles = []
    for metrics in ([False, True] if args.idle_s > 0 else []):
        idle, err = in_namespace(["--child-idle", str(args.idle_s)]
                                 + (["--child-metrics"] if metrics else []), args.idle_s + 120)
        if idle is None:
            failures.append(f"idle run{' with metrics' if metrics else ''}: {err.strip()}")
            continue
        idle["cpu_goal_percent"], idle["rss_goal_mb"] = CPU_GOAL_PERCENT, RSS_GOAL_MB
        if metrics:
            idle["scrape_goal_ms"] = SCRAPE_GOAL_MS
        idles.append(idle)
    if args.json:
        for s in summaries:
            print(json.dumps(s))
        for idle in idles:
            print(json.dumps({"agent": idle}))
        for failure in failures:
            print(json.dumps({"failure": failure}))
    else:
        print_table(summaries, idles, args.runs, failures)
    return 0 if not failures else 1


if __name__ == "__main__":
    sys.exit(main())
