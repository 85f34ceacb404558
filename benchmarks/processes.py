"""The process source: what sampling services costs the agent.

20 real processes (Python, 5 threads each, as a robot's services are),
sampled by ProcessSource at 10 Hz for about 5 s:

1. pids known (``pid_of``, as the supervisor gives them), with each reader:
   ``proc`` (one pread of /proc/PID/stat kept open, the default on Linux)
   and ``psutil`` (one ``Process.oneshot()`` a process a tick);
2. pids unknown: found by one scan of every process by command line, then
   followed (the observe-only case), with the default reader.

Printed: the CPU time of the sampler in % of one core (goal: < 0.5 %), the
mean cost of one tick and of one process sample, and of one scan.

Usage: python benchmarks/processes.py [--processes N] [--seconds S] [--hz HZ] [--json]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from candiag.model import parse_model  # noqa: E402
from candiag.sources.processes import READERS, ProcessSource  # noqa: E402

CHILD = ("import threading, time\n"
         "for _ in range(4): threading.Thread(target=time.sleep, args=(3600,), daemon=True).start()\n"
         "time.sleep(3600)\n")


def model_text(n: int) -> str:
    lines = ["name: bench", "services:"]
    for i in range(n):
        lines.append(f"  svc{i}: {{run: [{sys.executable}, -c, {json.dumps(CHILD)}, svc{i}]}}")
    return "\n".join(lines) + "\n"


def run(source: ProcessSource, seconds: float, hz: float) -> dict[str, float]:
    period = 1.0 / hz
    ticks = 0
    found = 0
    cpu0, wall0 = time.process_time(), time.monotonic()
    next_at = wall0
    while True:
        now = time.monotonic()
        if now - wall0 >= seconds:
            break
        samples = source.sample(now)
        found += sum(1 for s in samples.values() if s is not None and s.alive)
        ticks += 1
        next_at += period
        time.sleep(max(0.0, next_at - time.monotonic()))
    cpu, wall = time.process_time() - cpu0, time.monotonic() - wall0
    return {"ticks": ticks, "cpu_percent": 100 * cpu / wall, "tick_us": 1e6 * cpu / ticks,
            "sample_us": 1e6 * cpu / max(1, found), "found_per_tick": found / ticks}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--processes", type=int, default=20)
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--hz", type=float, default=10.0)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()

    model = parse_model(model_text(args.processes), "bench")
    children = [subprocess.Popen([sys.executable, "-c", CHILD, f"svc{i}"])
                for i in range(args.processes)]
    try:
        time.sleep(0.5)  # let them start their threads
        pids = {f"svc{i}": p.pid for i, p in enumerate(children)}
        known = {reader: run(ProcessSource(model, pids.get, reader=reader), args.seconds, args.hz)
                 for reader in READERS}

        scanning = ProcessSource(model)
        t = time.perf_counter()
        scanning.sample(time.monotonic())  # the scan finds them all
        scan_ms = 1e3 * (time.perf_counter() - t)
        scanned = run(scanning, args.seconds, args.hz)
        results = {"processes": args.processes, "hz": args.hz, "known_pids": known,
                   "found_by_scan": scanned, "first_tick_with_scan_ms": scan_ms,
                   "scans": scanning.scans}
    finally:
        for p in children:
            p.kill()
        for p in children:
            p.wait()
    if args.json:
        print(json.dumps(results, indent=2))
        return 0
    print(f"process source: {args.processes} processes at {args.hz:g} Hz for {args.seconds:g} s")
    rows = [(f"pids known, reader {reader}", r) for reader, r in known.items()]
    rows.append((f"found by scan, reader {scanning.reader}", scanned))
    for label, r in rows:
        print(f"  {label:28s} sampler CPU {r['cpu_percent']:.2f} % of one core "
              f"(goal < 0.5 %), {r['tick_us']:.0f} us a tick, {r['sample_us']:.1f} us a process,"
              f" {r['found_per_tick']:.0f} found a tick")
    print(f"  first tick with the scan: {scan_ms:.1f} ms ({scanning.scans} scan(s) in all)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
