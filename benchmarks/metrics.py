"""What a metrics scrape costs: the wall time from request to last byte and
the agent's CPU per scrape.

The demo's robot (models/robot.yaml, its agent with ``--metrics``, the
emulated nodes, the services and the broker) runs fault-free in a private
network, PID and mount namespace of its own (as ``benchmarks/recovery.py``
runs it; needs root). A scraper, a process of its own (not counted), asks
the endpoint N times with the Accept and Accept-Encoding headers Prometheus
sends (OpenMetrics, gzip; ``--text``: Prometheus' text format), twice: one scrape every ``--every-ms``
(default 100 ms), then N back to back. Per scrape it times the request
(connect, send) to the first and to the last byte, and checks the answer
(status 200, the format asked, the ``candiag_healthy`` sample).

The agent's CPU per scrape is the CPU of the process that hosts it (the
demo's, psutil) while the scraper runs, less what it costs unscraped over
the same time (measured just before, ``--idle-s``), over N. The machine's
load (1 min) is printed beside each run: the wall time depends on it.

Goal (issue 15): a scrape under 5 ms, p99 on a quiet machine and the
median under the usual load, without raising the agent's own CPU.

Usage: sudo python benchmarks/metrics.py [--scrapes N] [--every-ms MS] [--idle-s S] [--text] [--json]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import recovery  # noqa: E402  (the namespaces and the bus inside them)

SCRAPE_GOAL_MS = 5.0
#: what Prometheus 2.x asks for (scrape.go's acceptHeader)
PROMETHEUS_ACCEPT = ("application/openmetrics-text;version=1.0.0,application/openmetrics-text;"
                     "version=0.0.1;q=0.75,text/plain;version=0.0.4;q=0.5,*/*;q=0.1")
TEXT_ACCEPT = "text/plain;version=0.0.4"
#: the scraper, a process of its own in the namespace: one line of JSON,
#: [[ms to the last byte, ms to the first byte, bytes of the text, bytes on
#: the wire], ...]; it accepts gzip, as Prometheus does
SCRAPER = r"""
import gzip, json, socket, sys, time
host, port, every, n, accept = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4]), sys.argv[5]
request = (f"GET /metrics HTTP/1.1\r\nHost: {host}:{port}\r\nAccept: {accept}\r\n"
           "Accept-Encoding: gzip\r\nUser-Agent: candiag-benchmark\r\nConnection: close\r\n\r\n").encode()
want = b"application/openmetrics-text" if "openmetrics" in accept else b"text/plain"
out, clock = [], time.perf_counter
due = clock()
for _ in range(n):
    if every:
        due += every
        time.sleep(max(0.0, due - clock()))
    t0 = clock()
    first, chunks = None, []
    with socket.create_connection((host, port), timeout=10) as s:
        s.sendall(request)
        while True:
            data = s.recv(1 << 16)
            if not data:
                break
            if first is None:
                first = clock()
            chunks.append(data)
    t1 = clock()
    answer = b"".join(chunks)
    head, _, wire = answer.partition(b"\r\n\r\n")
    body = gzip.decompress(wire) if b"content-encoding: gzip" in head.lower() else wire
    if not head.startswith(b"HTTP/1.") or b" 200 " not in head.split(b"\r\n")[0] \
            or want not in head.lower() or b"\ncandiag_healthy " not in b"\n" + body:
        sys.exit("bad answer: " + head.decode(errors="replace"))
    out.append([(t1 - t0) * 1e3, (first - t0) * 1e3, len(body), len(wire)])
print(json.dumps(out))
"""


# -- inside the namespace ----------------------------------------------------------
def child(scrapes: int, every_s: float, idle_s: float, accept: str) -> int:
    import psutil

    from candiag.demo.robot import DemoRobot, wait_for

    workdir = Path(tempfile.mkdtemp(prefix="candiag-bench-"))
    robot = DemoRobot(recovery._bus(), workdir, lambda record: None, metrics=("127.0.0.1", 0))
    me = psutil.Process()

    def cpu() -> float:
        times = me.cpu_times()
        return times.user + times.system

    runs = []
    try:
        robot.start()
        if not wait_for(robot.healthy, 60, 0.1):
            raise SystemExit("error: the robot did not come up healthy")
        time.sleep(2.0)  # past the start-up
        port = robot.agent.metrics.port
        for every in (every_s, 0.0):
            t0, c0 = time.monotonic(), cpu()
            time.sleep(idle_s)
            idle_rate = (cpu() - c0) / (time.monotonic() - t0)  # CPU s per s, unscraped
            load = os.getloadavg()[0]
            t0, c0 = time.monotonic(), cpu()
            proc = subprocess.run([sys.executable, "-c", SCRAPER, "127.0.0.1", str(port), str(every),
                                   str(scrapes), accept], capture_output=True, text=True,
                                  timeout=60 + scrapes * (every + 1))
            wall, spent = time.monotonic() - t0, cpu() - c0
            if proc.returncode != 0:
                raise SystemExit(f"error: the scraper failed: {proc.stderr.strip()}")
            rows = json.loads(proc.stdout)
            runs.append({"every_ms": round(every * 1e3), "scrapes": len(rows),
                         "load_1min": round(load, 2), "load_1min_after": round(os.getloadavg()[0], 2),
                         "wall_ms": [r[0] for r in rows], "first_byte_ms": [r[1] for r in rows],
                         "bytes": [r[2] for r in rows], "wire_bytes": [r[3] for r in rows],
                         "agent_cpu_ms_per_scrape": round(1e3 * (spent - idle_rate * wall) / len(rows), 3),
                         "agent_idle_cpu_percent": round(100 * idle_rate, 2)})
        healthy = robot.healthy()
    finally:
        robot.close()
        shutil.rmtree(workdir, ignore_errors=True)
    print(json.dumps({"runs": runs, "healthy_at_end": healthy}))
    return 0


# -- outside -----------------------------------------------------------------------------
def percentile(values: list[float], q: float) -> float:
    """The q-th percentile (0..100), nearest rank."""
    ordered = sorted(values)
    return ordered[max(0, math.ceil(q / 100 * len(ordered)) - 1)]


def summarize(run: dict) -> dict:
    wall, first = run["wall_ms"], run["first_byte_ms"]
    return {"every_ms": run["every_ms"], "scrapes": run["scrapes"],
            "wall_ms": {"p50": round(statistics.median(wall), 2), "p99": round(percentile(wall, 99), 2),
                        "max": round(max(wall), 2)},
            "first_byte_ms_p50": round(statistics.median(first), 2),
            "within_goal": sum(w < SCRAPE_GOAL_MS for w in wall),
            "agent_cpu_ms_per_scrape": run["agent_cpu_ms_per_scrape"],
            "agent_idle_cpu_percent": run["agent_idle_cpu_percent"],
            "bytes": {"min": min(run["bytes"]), "max": max(run["bytes"])},
            "wire_bytes": {"min": min(run["wire_bytes"]), "max": max(run["wire_bytes"])},
            "load_1min": run["load_1min"], "load_1min_after": run["load_1min_after"]}


def print_table(summaries: list[dict], fmt: str, healthy: bool) -> None:
    print(f"metrics scrapes of the demo's agent ({fmt}; healthy at the end: "
          f"{'yes' if healthy else 'NO'}; goal < {SCRAPE_GOAL_MS:g} ms)\n")
    head = ("scrapes", "wall p50/p99/max ms", "first byte p50", f"< {SCRAPE_GOAL_MS:g} ms",
            "agent CPU/scrape", "bytes (on the wire)", "load 1 min")
    lines = [head]
    for s in summaries:
        w = s["wall_ms"]
        lines.append((f"{s['scrapes']} " + (f"every {s['every_ms']} ms" if s["every_ms"]
                                             else "back to back"),
                      f"{w['p50']:.2f}/{w['p99']:.2f}/{w['max']:.2f}", f"{s['first_byte_ms_p50']:.2f}",
                      f"{s['within_goal']}/{s['scrapes']}", f"{s['agent_cpu_ms_per_scrape']:.2f} ms",
                      f"{s['bytes']['min']}-{s['bytes']['max']} "
                      f"({s['wire_bytes']['min']}-{s['wire_bytes']['max']})",
                      f"{s['load_1min']:.2f}-{s['load_1min_after']:.2f}"))
    widths = [max(len(str(line[i])) for line in lines) for i in range(len(head))]
    for i, line in enumerate(lines):
        print("  ".join(str(v).ljust(w) for v, w in zip(line, widths)).rstrip())
        if i == 0:
            print("  ".join("-" * w for w in widths))
    print(f"\nagent CPU/scrape: the demo process's CPU while scraped, less its rate unscraped "
          f"({', '.join(str(s['agent_idle_cpu_percent']) + ' %' for s in summaries)} of a core "
          f"just before), over the scrapes")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scrapes", type=int, default=200, help="scrapes per run (default 200)")
    parser.add_argument("--every-ms", type=float, default=100.0,
                        help="the spaced run's period (default 100 ms)")
    parser.add_argument("--idle-s", type=float, default=5.0,
                        help="seconds unscraped before each run, for the CPU it costs anyway")
    parser.add_argument("--text", action="store_true",
                        help="ask for Prometheus' text format (default: OpenMetrics, as Prometheus)")
    parser.add_argument("--json", action="store_true", help="one JSON object per run")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.scrapes < 1 or args.every_ms <= 0 or args.idle_s <= 0:
        print("error: --scrapes must be >= 1, --every-ms and --idle-s > 0", file=sys.stderr)
        return 2
    accept = TEXT_ACCEPT if args.text else PROMETHEUS_ACCEPT
    if args.child:
        from candiag.demo import environment

        environment.end_with_parent()
        return child(args.scrapes, args.every_ms / 1e3, args.idle_s, accept)
    if os.geteuid() != 0 or shutil.which("unshare") is None:
        print("error: needs root and unshare (private network and PID namespaces)", file=sys.stderr)
        return 2
    timeout = 180 + 2 * args.idle_s + args.scrapes * (args.every_ms / 1e3 + 1)
    answer, err = recovery.in_namespace(
        ["--child", "--scrapes", str(args.scrapes), "--every-ms", str(args.every_ms),
         "--idle-s", str(args.idle_s)] + (["--text"] if args.text else []),
        timeout, script=Path(__file__))
    if answer is None:
        print(f"error: the run failed: {err.strip()}", file=sys.stderr)
        return 1
    summaries = [summarize(run) for run in answer["runs"]]
    if args.json:
        for s in summaries:
            print(json.dumps({**s, "healthy_at_end": answer["healthy_at_end"]}))
    else:
        print_table(summaries, "Prometheus' text format" if args.text else "OpenMetrics",
                    answer["healthy_at_end"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
