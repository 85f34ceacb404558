#!/usr/bin/env python3
"""How much slower the guest is than the host, measured: the VM tier's time scale.

    python tools/vmtest/calibrate.py measure [--parallel N] [--repeat R]
    python tools/vmtest/calibrate.py scale --reference HOST.json [--margin M] [--floor F]
                                           [--env-out FILE]

Under TCG the guest's speed depends on the host's CPU and on what else the
host runs, so the SocketCAN tier's one time factor (``CANDIAG_TIME_SCALE``)
is measured at every run instead of assumed. ``measure`` times a short,
deterministic workload like what the tests do, in three parts:

``startup``  a process start: a new Python that imports python-can, canopen
             and paho (what every robot service, the emulator and pytest's
             children do first); the median of two starts, after one to
             warm the file cache (the guest reads the host's files over 9p);
``frames``   1,000 frames through python-can, sent on one Bus and received
             on another behind a kernel filter: ``socketcan`` where a vcan
             interface is up (the guest; a host with vcan0), else python-can's
             ``virtual`` interface (a host without SocketCAN);
``cpu``      a fixed pure-Python loop (dicts, arithmetic, struct packing).

``--parallel N`` runs N copies at once and keeps, per part, the slowest: the
tests run several processes at once (the robot, the agent, pytest), so what
counts is the speed of a guest whose CPUs are all busy, and a host core
taken by another process shows there. run.py measures the host with one
copy (the best of three runs: the host CPU's own speed) and the guest with
two (``--smp 2``).

``scale`` measures the guest and compares it with the host's figures: the
factor is the guest's total time over the host's for the same parts, and
the scale ``max(floor, margin x factor)``, rounded up to a tenth. It prints
one line with both (the tier's first line) and writes
``CANDIAG_TIME_SCALE`` and ``CANDIAG_GUEST_FACTOR`` as shell assignments
to ``--env-out`` for the job to source.

Standard library and python-can only; every subprocess gets an argv list.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import struct
import subprocess
import sys
import time
from pathlib import Path

PARTS = ("startup", "frames", "cpu")
FRAMES = 1000
#: sends of a frame that does not come back within a second, before giving up
RESENDS = 3
CPU_STEPS = 200_000
STARTUP_CODE = "import can, canopen, paho.mqtt.client"
DEFAULT_MARGIN = 1.5
DEFAULT_FLOOR = 3.0


def measure_startup(python: str = sys.executable, starts: int = 1) -> float:
    """The median wall time of ``starts`` Python start-ups with the project's
    imports, after one that warms the file cache."""
    argv = [python, "-c", STARTUP_CODE]
    times = []
    for i in range(starts + 1):
        t0 = time.perf_counter()
        subprocess.run(argv, check=True, stdin=subprocess.DEVNULL)
        if i:
            times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _socketcan_channel() -> str | None:
    """A vcan interface that is up, or None (then the host's virtual bus is used)."""
    channel = os.environ.get("CANDIAG_VCAN", "vcan0")
    try:
        flags = int(Path(f"/sys/class/net/{channel}/flags").read_text(), 16)
    except (OSError, ValueError):
        return None
    return channel if flags & 0x1 else None


def measure_frames(channel: str | None, can_id: int, frames: int = FRAMES) -> tuple[float, str]:
    """Seconds for ``frames`` send/receive round trips, and the interface used."""
    import can

    if channel is not None:
        kwargs = {"interface": "socketcan", "channel": channel}
    else:
        kwargs = {"interface": "virtual", "channel": f"calibrate-{os.getpid()}"}
    tx = can.Bus(**kwargs)
    rx = can.Bus(**kwargs, can_filters=[{"can_id": can_id, "can_mask": 0x7FF}])
    try:
        msg = can.Message(arbitration_id=can_id, data=bytes(8), is_extended_id=False)
        t0 = time.perf_counter()
        for i in range(frames):
            msg.data[0] = i & 0xFF
            for _ in range(RESENDS):  # (once, a first frame in a CI run never arrived)
                tx.send(msg)
                got = rx.recv(timeout=1.0)
                if got is not None and got.arbitration_id == can_id:
                    break
            else:
                raise RuntimeError(f"frame {i} of {frames} not received on {kwargs} "
                                   f"({RESENDS} sends)")
        return time.perf_counter() - t0, kwargs["interface"]
    finally:
        tx.shutdown()
        rx.shutdown()


def measure_cpu(steps: int = CPU_STEPS) -> float:
    t0 = time.perf_counter()
    table: dict[int, int] = {}
    acc = 0
    pack = struct.Struct("<IHB").pack
    for i in range(steps):
        acc = (acc * 31 + i) & 0xFFFFFFFF
        table[i & 1023] = acc
        if i % 7 == 0:
            acc ^= len(pack(acc, i & 0xFFFF, i & 0xFF))
    if len(table) != 1024:
        raise RuntimeError("cpu workload went wrong")
    return time.perf_counter() - t0


def measure_once(index: int = 0) -> dict:
    """One copy of the workload: {part: seconds, "interface": ...}."""
    channel = _socketcan_channel()
    frames_s, interface = measure_frames(channel, 0x5A0 + index)
    return {"startup": measure_startup(), "frames": frames_s, "cpu": measure_cpu(),
            "interface": interface}


def measure(parallel: int = 1, repeat: int = 1) -> dict:
    """Per part the slowest of ``parallel`` copies run at once; of ``repeat``
    such rounds, per part the fastest."""
    rounds = []
    for _ in range(max(1, repeat)):
        if parallel <= 1:
            copies = [measure_once()]
        else:
            procs = [subprocess.Popen([sys.executable, __file__, "measure", "--index", str(i)],
                                      stdout=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True)
                     for i in range(parallel)]
            copies = []
            for proc in procs:
                out, _ = proc.communicate()
                if proc.returncode != 0:
                    raise RuntimeError(f"a measuring copy exited with {proc.returncode}")
                copies.append(json.loads(out))
        rounds.append({part: max(c[part] for c in copies) for part in PARTS}
                      | {"interface": copies[0]["interface"]})
    best = {part: min(r[part] for r in rounds) for part in PARTS}
    return best | {"interface": rounds[0]["interface"], "parallel": parallel}


def factor_of(guest: dict, host: dict) -> float:
    """The guest's total time over the host's, over the parts both measured."""
    return sum(guest[p] for p in PARTS) / sum(host[p] for p in PARTS)


def scale_of(factor: float, margin: float = DEFAULT_MARGIN, floor: float = DEFAULT_FLOOR) -> float:
    return max(floor, math.ceil(margin * factor * 10) / 10)


def describe(guest: dict, host: dict) -> str:
    return ", ".join(f"{p} {guest[p] * 1000:.0f}/{host[p] * 1000:.0f} ms" for p in PARTS) + \
        f" (guest/host; frames on {guest['interface']}/{host['interface']})"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="tools/vmtest/calibrate.py",
                                description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    m = sub.add_parser("measure", help="time the workload, print JSON")
    m.add_argument("--parallel", type=int, default=1)
    m.add_argument("--repeat", type=int, default=1)
    m.add_argument("--index", type=int, default=None, help=argparse.SUPPRESS)
    s = sub.add_parser("scale", help="measure here, compare with the host's, print the scale")
    s.add_argument("--reference", type=Path, required=True, help="the host's `measure` JSON")
    s.add_argument("--parallel", type=int, default=2)
    s.add_argument("--margin", type=float, default=DEFAULT_MARGIN)
    s.add_argument("--floor", type=float, default=DEFAULT_FLOOR)
    s.add_argument("--env-out", type=Path, default=None)
    args = p.parse_args(argv)
    if args.cmd == "measure":
        result = (measure_once(args.index) if args.index is not None
                  else measure(args.parallel, args.repeat))
        print(json.dumps(result))
        return 0
    host = json.loads(args.reference.read_text())
    t0 = time.monotonic()
    try:
        guest = measure(args.parallel)
    except (RuntimeError, OSError, ValueError) as exc:  # once more, then it is the run's error
        print(f"vmtest: measuring the guest failed ({exc}); measuring again", flush=True)
        guest = measure(args.parallel)
    factor = round(factor_of(guest, host), 2)  # as written out: the scale follows from it
    scale = scale_of(factor, args.margin, args.floor)
    print(f"vmtest: guest measured {factor:.1f}x slower than the host "
          f"({describe(guest, host)}, {args.parallel} copies at once, {time.monotonic() - t0:.0f} s); "
          f"CANDIAG_TIME_SCALE={scale:g} (margin {args.margin:g}, floor {args.floor:g})", flush=True)
    if args.env_out is not None:
        args.env_out.write_text(f"CANDIAG_TIME_SCALE={scale:g}\nCANDIAG_GUEST_FACTOR={factor:g}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
