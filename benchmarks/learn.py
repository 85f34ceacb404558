"""Learning speed: `candiag model learn` on an hour of the robot's traffic.

Generates a candump log of the robot's bus as models/robot.yaml has it
(SYNC every 20 ms with 0.5 ms of jitter, the drive's and the sonar's TPDO1
1-2 ms after each SYNC, both heartbeats every 100 ms, the drive's RPDO1 as
the CAN service sends it, event-driven at about 14 a second): about
700,000 frames an hour. Then times `candiag model learn LOG -o OUT` in a
child process (python-can's log reader included) and prints its wall time
and peak RSS, for the full length and for a tenth of it (memory flat in
the recording's length: the two peaks should match), and the learned
bounds beside the hand-written ones of models/robot.yaml.

Usage: python benchmarks/learn.py [--minutes N] [--keep DIR]
"""

from __future__ import annotations

import argparse
import os
import random
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from candiag.model import load_model  # noqa: E402

T0 = 1_700_000_000.0


def write_robot_log(path: Path, seconds: float, seed: int = 1) -> int:
    """The robot's bus for ``seconds`` as a candump log; returns the frame count."""
    rng = random.Random(seed)
    frames: list[tuple[float, str]] = []
    n = 0
    with open(path, "w", encoding="ascii") as out:
        next_rpdo = rng.expovariate(14.0)
        cycles = int(seconds / 0.02)
        for i in range(cycles):
            t = i * 0.02
            sync = t + rng.gauss(0, 0.0005)
            frames.append((sync, "080#"))
            frames.append((sync + rng.uniform(0.0008, 0.0016), f"182#{rng.getrandbits(64):016X}"))
            frames.append((sync + rng.uniform(0.0012, 0.0022), f"183#{rng.getrandbits(64):016X}"))
            if i % 5 == 0:
                frames.append((t + 0.004 + rng.uniform(0, 0.001), "702#05"))
                frames.append((t + 0.006 + rng.uniform(0, 0.001), "703#05"))
            while next_rpdo < t + 0.02:
                frames.append((next_rpdo, f"202#{rng.getrandbits(32):08X}"))
                next_rpdo += rng.expovariate(14.0)
            if i % 500 == 499 or i == cycles - 1:  # written in blocks, in time order
                frames.sort()
                out.writelines(f"({T0 + ts:.6f}) can0 {body}\n" for ts, body in frames)
                n += len(frames)
                frames = []
    return n


def time_learn(log: Path, out: Path) -> tuple[float, float]:
    """Wall time (s) and peak RSS (MB) of ``candiag model learn`` on ``log``,
    in a child of its own (its own rusage, from wait4)."""
    with tempfile.TemporaryFile() as err:
        start = time.perf_counter()
        proc = subprocess.Popen([sys.executable, "-m", "candiag", "model", "learn", str(log),
                                 "-o", str(out), "--force"], cwd=ROOT,
                                stdout=subprocess.DEVNULL, stderr=err)
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - start
        proc.returncode = os.waitstatus_to_exitcode(status)
        if proc.returncode != 0:
            err.seek(0)
            raise SystemExit(f"model learn failed ({proc.returncode}): {err.read().decode()}")
    return wall, usage.ru_maxrss / 1024


def bounds_table(learned: Path) -> list[str]:
    """robot.yaml's bus-level bounds beside the learned ones."""
    hand, got = load_model(ROOT / "models" / "robot.yaml"), load_model(learned)

    def key(model, obs):
        if obs.connection is not None:
            conn = model.connections[obs.connection]
            after = obs.params.get("after")
            return obs.type.value, conn.cob_id, after and model.connections[after].cob_id
        if obs.type.value == "bus_state":
            return obs.type.value, None, None
        return obs.type.value, model.components[obs.component].params["node_id"], None

    learned_by = {key(got, o): (oid, o) for oid, o in got.observers.items()
                  if o.type.value in ("periodic_frame", "conditional_frame", "heartbeat", "emcy",
                                      "bus_state")}
    names = ("max_gap_ms", "min_gap_ms", "dlc", "within_ms", "consumer_ms", "max_error_rate", "silent_ms")
    lines = [f"{'robot.yaml':<18} {'hand-written':<34} {'learned':<20} learned bounds"]
    for oid, obs in hand.observers.items():
        if obs.type.value not in ("periodic_frame", "conditional_frame", "heartbeat", "emcy",
                                  "bus_state"):
            continue
        k = key(hand, obs)
        mine = {n: obs.params.get(n) for n in names if obs.params.get(n) is not None}
        if k in learned_by:
            lid, lobs = learned_by[k]
            theirs = {n: lobs.params.get(n) for n in names if lobs.params.get(n) is not None}
        else:
            lid, theirs = "-", {}
        fmt = lambda d: ", ".join(f"{n}={v}" for n, v in d.items()) or "-"  # noqa: E731
        lines.append(f"{oid:<18} {fmt(mine):<34} {lid:<20} {fmt(theirs)}")
    return lines


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=60.0, help="recording length (default 60)")
    parser.add_argument("--keep", help="keep the logs and models in this folder")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(args.keep) if args.keep else Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        results = []
        for minutes in (args.minutes / 10, args.minutes):
            log = folder / f"robot-{minutes:g}min.log"
            start = time.perf_counter()
            frames = write_robot_log(log, minutes * 60)
            made = time.perf_counter() - start
            out = folder / f"robot-{minutes:g}min.yaml"
            wall, rss = time_learn(log, out)
            results.append((minutes, frames, wall, rss, out))
            print(f"{minutes:g} min: {frames} frames ({log.stat().st_size / 1e6:.1f} MB log, "
                  f"made in {made:.1f} s): learned in {wall:.2f} s "
                  f"({frames / wall:,.0f} frames/s), peak RSS {rss:.1f} MB", flush=True)
        print()
        print("\n".join(bounds_table(results[-1][4])))
    return 0


if __name__ == "__main__":
    sys.exit(main())
