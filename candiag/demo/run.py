"""The live demo: start the emulated robot and the agent, pull the scripted
faults one after another, print a timeline like the paper's Figure 3 and a
summary table."""

from __future__ import annotations

import json
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any, TextIO

from ..agent.control import ControlServer
from ..paths import private_runtime_dir
from .environment import BusChoice
from .robot import FAULTS, FAULTS_BY_NAME, DemoRobot, wait_for



def demo_socket_path() -> Path:
    """The demo's control socket (inject, status), in this user's private
    directory (0700): ``TMPDIR/candiag-UID/demo.sock``."""
    return private_runtime_dir() / "demo.sock"


START_TIMEOUT_S = 30.0
RECOVER_TIMEOUT_S = 30.0


class Timeline:
    """Collects the agent's events; prints them relative to the fault."""

    SHOWN = {"violated", "diagnosis", "plan", "step", "node reinit", "bus restart", "repaired",
             "repair failed", "recovered", "not recovered", "persisted", "gave up",
             "permanent fault", "channel lost", "channel up", "notice"}

    def __init__(self, out: TextIO | None) -> None:
        self.out = out
        self.events: list[dict] = []
        self.lock = threading.Lock()
        self.t0: float | None = None

    def mark(self, t0: float, text: str) -> None:
        with self.lock:
            self.t0 = t0
        self._print(0.0, text)

    def on_event(self, record: dict) -> None:
        with self.lock:
            self.events.append(record)
            t0 = self.t0
        if t0 is None or record["event"] not in self.SHOWN:
            return
        self._print(record["t"] - t0, _describe(record))

    def _print(self, dt: float, text: str) -> None:
        if self.out is not None and text:
            print(f"  {dt:+8.3f} s  {text}", file=self.out, flush=True)

    def since(self, t0: float) -> list[dict]:
        with self.lock:
            return [e for e in self.events if e["t"] >= t0]


def _describe(e: dict) -> str:
    kind = e["event"]
    if kind == "violated":
        return f"observer violated: {e['observer']} ({e['detail']})"
    if kind == "diagnosis":
        comps = e.get("components") or []
        return ("diagnosis: " + (", ".join(f"AB({c})" for c in comps) if comps
                                 else "all services work properly"))
    if kind == "plan":
        steps = "; ".join(f"{s['action']} {s['component']}" for s in e.get("steps", []))
        return f"repair plan: {steps or 'nothing'}"
    if kind == "step":
        return f"  {e['action']} {e['component']}: {'ok' if e['ok'] else 'FAILED ' + str(e.get('error'))}" \
               f" ({e['duration_ms']:.0f} ms)"
    if kind == "recovered":
        return "recovered: every observer ok again"
    return f"{kind}: " + ", ".join(f"{k}={v}" for k, v in e.items() if k not in ("wall", "t", "event"))


def measure(fault: str, expected: tuple[str, ...], t0: float, events: list[dict]) -> dict[str, Any]:
    violated = [e for e in events if e["event"] == "violated"]
    diagnoses = [e for e in events if e["event"] == "diagnosis" and e.get("components")]
    plans = [e for e in events if e["event"] == "plan" and not e.get("dry_run")]
    recovered = [e for e in events if e["event"] == "recovered"]
    first_diag = diagnoses[0] if diagnoses else None
    diagnosis = first_diag["components"] if first_diag else []
    final = diagnoses[-1]["components"] if diagnoses else []
    restarted = sorted({c for p in plans for c in p.get("restart", [])})
    return {
        "fault": fault,
        "expected": list(expected),
        "diagnosis": diagnosis,
        "final_diagnosis": final,
        "correct": diagnosis == list(expected) and bool(recovered) and len(plans) == 1,
        "detect_ms": round((min(e.get("at", e["t"]) for e in violated) - t0) * 1e3, 1) if violated else None,
        "diagnosis_ms": round((first_diag["t"] - t0) * 1e3, 1) if first_diag else None,
        "recover_ms": round((recovered[0]["t"] - t0) * 1e3, 1) if recovered else None,
        "restarted": restarted,
        "repairs": len(plans),
    }


def run_demo(bus: BusChoice, faults: list[str], *, as_json: bool, keep_running: bool,
             out: TextIO = sys.stdout, settle_s: float | None = None) -> int:
    workdir = Path(tempfile.mkdtemp(prefix="candiag-demo-"))
    show = None if as_json else out
    _log_to_file(workdir / "candiag.log")
    timeline = Timeline(show)
    robot = DemoRobot(bus, workdir, timeline.on_event, settle_s=settle_s)
    server = ControlServer(demo_socket_path(), lambda req: _control(robot, req))
    rows: list[dict] = []
    try:
        server.start()  # first: a second demo must fail before it starts a robot
        if show:
            print(f"candiag demo: the robot of models/robot.yaml on {bus.where}; broker "
                  f"{robot.broker.name} on 127.0.0.1:{robot.port}; logs in {workdir}", file=show)
        robot.start()
        if not wait_for(robot.healthy, START_TIMEOUT_S, 0.1):
            report = robot.agent.report()
            print(f"error: the robot did not come up healthy within {START_TIMEOUT_S:g} s; "
                  f"violated: {', '.join(report['violated']) or 'none'}; logs in {workdir}",
                  file=sys.stderr)
            return 2
        if show:
            print(f"robot up: every observer ok; settle time "
                  f"{robot.agent.monitor.settle_s * 1e3:.0f} ms\n", file=show)
        for name in faults:
            fault = FAULTS_BY_NAME[name]
            time.sleep(0.5)
            t0 = time.monotonic()
            timeline.mark(t0, f"fault injected: {fault.description}")
            robot.inject(name)
            wait_for(lambda: any(e["event"] in ("recovered", "gave up")
                                 for e in timeline.since(t0)), RECOVER_TIMEOUT_S, 0.05)
            row = measure(name, fault.expected, t0, timeline.since(t0))
            rows.append(row)
            wait_for(robot.healthy, 10.0, 0.1)  # settle before the next fault
            if show:
                print("", file=show)
        if as_json:
            print(json.dumps(rows, indent=2), file=out)
        else:
            _table(rows, out)
        if keep_running:
            if show:
                print(f"\nthe robot keeps running: candiag inject FAULT, candiag status (the "
                      f"demo's), candiag status --socket {workdir / 'agent.sock'}; Ctrl-C ends",
                      file=show)
            threading.Event().wait()
        return 0 if all(r["correct"] for r in rows) else 1
    except KeyboardInterrupt:
        return 130
    finally:
        server.stop()
        robot.close()
        shutil.rmtree(workdir, ignore_errors=True)


def _log_to_file(path: Path) -> None:
    """The timeline is the demo's console; log lines go to a file (errors
    still reach the console)."""
    import logging

    root = logging.getLogger()
    for handler in root.handlers:
        if handler.level < logging.ERROR and root.level > logging.DEBUG:
            handler.setLevel(logging.ERROR)
    file_handler = logging.FileHandler(path)
    file_handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root.addHandler(file_handler)
    root.setLevel(min(root.level, logging.INFO))


def _control(robot: DemoRobot, request: dict) -> dict:
    if request.get("cmd") == "ping":
        return {"pong": True}
    if request.get("cmd") == "inject":
        robot.inject(str(request.get("fault")))
        return {"injected": request.get("fault")}
    if request.get("cmd") == "faults":
        return {"faults": [f.name for f in FAULTS]}
    if request.get("cmd") == "status":
        return robot.agent.report()
    return {"error": "known commands: inject, faults, status, ping"}


def _table(rows: list[dict], out: TextIO) -> None:
    head = ("fault", "expected", "diagnosis", "correct", "detect ms", "diagnosis ms", "recover ms",
            "restarted")
    lines = [head]
    for r in rows:
        lines.append((r["fault"], ",".join(r["expected"]), ",".join(r["diagnosis"]) or "-",
                      "yes" if r["correct"] else "NO", _num(r["detect_ms"]), _num(r["diagnosis_ms"]),
                      _num(r["recover_ms"]), ",".join(r["restarted"]) or "-"))
    widths = [max(len(str(line[i])) for line in lines) for i in range(len(head))]
    for i, line in enumerate(lines):
        print("  ".join(str(v).ljust(w) for v, w in zip(line, widths)), file=out)
        if i == 0:
            print("  ".join("-" * w for w in widths), file=out)
    good = sum(r["correct"] for r in rows)
    print(f"\n{good} of {len(rows)} faults diagnosed correctly and recovered", file=out)


def _num(value: float | None) -> str:
    return "-" if value is None else f"{value:.0f}"
