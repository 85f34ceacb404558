"""The agent's loop thread: what one idle tick costs, part by part.

The demo model's agent (models/robot.yaml), built as ``candiag run`` builds
it (:class:`candiag.agent.runner.Agent`, not started: no bus, no broker),
driven by a fake clock through a fault-free robot: SYNC and both TPDOs
every 20 ms, heartbeats every 100 ms, the services' events and calls at
their periods, fed as the readers feed them (frames in batches 200 ms
apart, the tap's as well, neither in step with the loop). The loop's work
per wake-up is timed with ``time.thread_time()``: the process sample
(``Agent._sample``: ProcessSource.sample of nine real processes, and
feed_samples; the two watched for progress are this one, with six
threads, whose CPU time advances by the fake clock's ticks too) and
the core's tick (``AgentCore.tick``: Monitor.tick, the observers), as
``Agent.run`` calls them every 200 ms while all is well.

Warm: ticks back to back (the clock is fake). Cold: a real sleep of the
loop's period before each tick, as the live loop has, so that caches and
branch predictors have forgotten the code meanwhile (an approximation:
nothing else runs on the machine in between but what happens to).

No figure here is the live agent's CPU (that is benchmarks/recovery.py's);
this one runs no robot and measures only the loop's own code.

Figures: benchmarks/results/loop.txt.

Usage: python benchmarks/loop.py [--ticks N] [--cold-ticks N] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import random
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import can  # noqa: E402

from candiag.agent.runner import Agent  # noqa: E402
from candiag.agent.wiring import fed_by  # noqa: E402
from candiag.model.loader import load_model  # noqa: E402
from candiag.sources.processes import ProcessSource  # noqa: E402

ROBOT = Path(__file__).resolve().parents[1] / "models" / "robot.yaml"
#: the loop's idle period (Agent idle_tick_s and sample_s)
TICK_S = 0.2
#: the readers' batches (Agent frame_coalesce_s, channel_batch_s), off the loop's step
BATCH_S = 0.2
FRAMES_AT, CHANNEL_AT = 0.07, 0.13

SLEEPER = "import threading, time\nfor _ in range(5): threading.Thread(target=time.sleep, args=(3600,), daemon=True).start()\ntime.sleep(3600)\n"

EVENTS = {"robot/event/MotionDelta": 0.05, "robot/event/ObjectMeasurement": 0.1,
          "robot/event/Behavior": 0.1, "robot/event/Plan": 0.2}
CALLS = {"robot/call/can/drive": 0.05, "robot/call/can/sonar": 0.1, "robot/call/motion": 0.1,
         "robot/call/rangesensor": 0.1, "robot/call/goal": 0.1, "robot/call/laser": 0.1}


def robot_input(until: float, seed: int = 1) -> list[tuple[float, str, Any]]:
    """(time, kind, what) of a fault-free robot up to ``until``, sorted."""
    rng = random.Random(seed)
    out: list[tuple[float, str, Any]] = []
    t = 0.001
    while t < until:  # the CAN service's SYNC, the nodes' TPDOs after it
        out.append((t, "frame", can.Message(arbitration_id=0x080, data=b"", is_extended_id=False)))
        out.append((t + 0.0010 + rng.uniform(0, 2e-4), "frame",
                    can.Message(arbitration_id=0x182, data=bytes(8), is_extended_id=False)))
        out.append((t + 0.0015 + rng.uniform(0, 2e-4), "frame",
                    can.Message(arbitration_id=0x183, data=bytes(8), is_extended_id=False)))
        t += 0.02 + rng.uniform(-2e-4, 2e-4)
    for node, phase in ((2, 0.013), (3, 0.057)):
        t = phase
        while t < until:
            out.append((t, "frame", can.Message(arbitration_id=0x700 + node, data=b"\x05",
                                                is_extended_id=False)))
            t += 0.1
    t = 0.004
    while t < until:  # Motion's command to the drive
        out.append((t, "frame", can.Message(arbitration_id=0x202, data=bytes(4), is_extended_id=False)))
        t += 0.05
    for i, (topic, period) in enumerate(EVENTS.items()):
        t = 0.003 + 0.011 * i
        while t < until:
            out.append((t + rng.uniform(0, 0.004), "event", topic))
            if topic.endswith("ObjectMeasurement"):
                out.append((t + 0.006, "event", "robot/event/WorldState"))
            t += period
    for i, (topic, period) in enumerate(CALLS.items()):
        t, corr = 0.005 + 0.007 * i, 0
        while t < until:
            out.append((t, "request", (topic, corr)))
            out.append((t + 0.002 + rng.uniform(0, 0.003), "response", (topic, corr)))
            corr += 1
            t += period
    out.sort(key=lambda e: e[0])
    return out


class Harness:
    """The demo's agent, its readers replaced by a scripted robot."""

    def __init__(self, children: dict[str, int], tmp: Path, seconds: float) -> None:
        self.now = 0.0
        model = load_model(ROBOT)
        self.agent = agent = Agent(model, event_log=tmp / "events.jsonl", socket_path=None,
                                   log_dir=tmp, clock=lambda: self.now)
        agent.processes = ProcessSource(model, children.get, waker=agent._waker)
        from candiag.agent.wiring import ObserverSink

        self.router = agent.routers["can0"]
        self.sink = ObserverSink(model, agent.logics, agent.lock, "mqtt", monitor=agent.monitor)
        self.horizons = {"can0": 0.0, "mqtt": 0.0}
        agent.monitor.set_horizons(
            [(lambda: self.horizons["can0"], fed_by(model, "can0")),
             (lambda: self.horizons["mqtt"], fed_by(model, "mqtt"))], names=["can0", "mqtt"])
        self.events: list[dict] = []
        agent.on_event = self.events.append
        script = robot_input(seconds + 1.0)
        self.input = {"can0": [e for e in script if e[1] == "frame"],
                      "mqtt": [e for e in script if e[1] != "frame"]}
        self._next = {"can0": 0, "mqtt": 0}
        agent.core.start(0.0)

    def deliver(self, upto: float) -> None:
        """Route what the readers' batches delivered up to ``upto``."""
        for name, phase in (("can0", FRAMES_AT), ("mqtt", CHANNEL_AT)):
            k = int((upto - phase) // BATCH_S)
            if k < 0:
                continue
            horizon = self.horizons[name] = phase + k * BATCH_S
            queue = self.input[name]
            while self._next[name] < len(queue) and queue[self._next[name]][0] <= horizon:
                self._route(*queue[self._next[name]])
                self._next[name] += 1

    def _route(self, t: float, kind: str, what: Any) -> None:
        with self.agent.lock:
            if kind == "frame":
                self.router.route(t, what)
        if kind == "event":
            self.sink.on_event(t, what, b"{}")
        elif kind == "request":
            self.sink.on_call_request(t, *what)
        elif kind == "response":
            self.sink.on_call_response(t, *what)

    def tick(self, now: float) -> tuple[float, float]:
        """One wake-up of Agent.run while all is well: (sample, core) CPU s."""
        self.now = now
        agent = self.agent
        t0 = time.thread_time()
        agent._sample(now)
        t1 = time.thread_time()
        if agent.monitor.violated() and agent.monitor.settled_by_clock(now) \
                and not agent.monitor.delivered(now):
            pass  # (a flush: never while all is well)
        with agent.lock:
            decision = agent.core.tick(now)
        agent.monitor.violated()
        t2 = time.thread_time()
        assert decision is None
        return t1 - t0, t2 - t1


def measure(children: dict[str, int], ticks: int, cold: bool) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        h = Harness(children, Path(tmp), (ticks + 20) * TICK_S)
        samples, cores = [], []
        for k in range(1, ticks + 21):
            now = k * TICK_S + 0.0003
            h.deliver(now)
            if cold:
                time.sleep(TICK_S)
            s, c = h.tick(now)
            if k > 20:  # past the start: every observer has judged once
                samples.append(s)
                cores.append(c)
        states = {l.state.value for l in h.agent.logics.values()}
        bad = [oid for oid, l in h.agent.logics.items() if l.state.value != "ok"]
        h.agent.processes.close()
        h.agent.log.close()
    return {"ticks": ticks, "sample_us": 1e6 * statistics.mean(samples),
            "core_us": 1e6 * statistics.mean(cores),
            "sample_median_us": 1e6 * statistics.median(samples),
            "core_median_us": 1e6 * statistics.median(cores),
            "total_us": 1e6 * (statistics.mean(samples) + statistics.mean(cores)),
            "states": sorted(states), "not_ok": bad,
            "events": [e["event"] for e in h.events if e["event"] not in ("started", "ok")]}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ticks", type=int, default=2000)
    parser.add_argument("--cold-ticks", type=int, default=100)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    model = load_model(ROBOT)
    services = [c for c, comp in model.components.items() if comp.kind.value == "service"]
    progress = {o.component for o in model.observers.values() if o.type.value == "progress"}
    procs = {s: subprocess.Popen([sys.executable, "-c", SLEEPER, s])
             for s in services if s not in progress}
    for _ in range(5):  # a sample of this process shows six threads, as Motion's must
        threading.Thread(target=time.sleep, args=(3600,), daemon=True).start()
    try:
        time.sleep(0.5)  # their threads started
        children = {s: p.pid for s, p in procs.items()}
        children.update({s: os.getpid() for s in progress})
        result = {"warm": measure(children, args.ticks, cold=False)}
        if args.cold_ticks:
            result["cold"] = measure(children, args.cold_ticks, cold=True)
    finally:
        for p in procs.values():
            p.kill()
        for p in procs.values():
            p.wait()
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    for name, r in result.items():
        print(f"{name:5s} {r['ticks']} ticks: sample {r['sample_us']:.0f} us (median "
              f"{r['sample_median_us']:.0f}), core tick {r['core_us']:.0f} us (median "
              f"{r['core_median_us']:.0f}), total {r['total_us']:.0f} us a tick; "
              f"not ok: {', '.join(r['not_ok']) or '-'}; events: {', '.join(r['events']) or '-'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
