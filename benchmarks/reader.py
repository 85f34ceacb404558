"""The frame reader's CPU per frame on the demo's traffic, part by part,
warm (loops of the same code; the agent's reader, run cold after each
200 ms sleep, costs about three times as much live).

The demo's can0 (models/robot.yaml): per 20 ms a SYNC (0x080, DLC 0) and
the two TPDO1s (0x182, 0x183, 8 bytes), an RPDO1 (0x202, 4 bytes, no
observer) every other cycle, the two heartbeats (0x702, 0x703) every
fifth: some 195 frames/s, batches of 39 frames (one per 200 ms).

1. decode: a udp_multicast datagram to a frame, python-can's
   ``unpack_message`` against the drain's own decoding.
2. drain: ``MulticastDrain.read`` on a real udp_multicast bus, a batch sent
   and then read until None (the None included), in a private network
   namespace (the script re-runs itself in one: multicast never leaves it).
3. route: ``FrameRouter.route`` of the robot model's can0, its observers
   fed.
4. loop: ``FrameSource._run``'s batch loop around a reader that hands out
   ready frames (python-can's bus.recv of a list), routing nowhere, and
   with the real router (each batch's frames stamped over the 200 ms
   before it, a clock of the source's that moves 200 ms a sleep).

Usage: python benchmarks/reader.py [--runs N] [--json]   (needs root for the namespace)
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import can

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from candiag.bus.source import FrameSource  # noqa: E402
from candiag.model import load_model  # noqa: E402
from candiag.monitor import Monitor  # noqa: E402
from candiag.observers.frames import routers_for  # noqa: E402

ROBOT = ROOT / "models" / "robot.yaml"
BATCH = 39
GROUP, PORT = "239.74.163.9", 43119
_IN_NETNS = "CANDIAG_BENCH_NETNS"


def demo_frames(n: int) -> list[can.Message]:
    """``n`` frames of the demo's can0, 20 ms cycles as the module says."""
    out: list[can.Message] = []
    cycle = 0
    while len(out) < n:
        out.append(can.Message(arbitration_id=0x080, dlc=0, is_extended_id=False))
        out.append(can.Message(arbitration_id=0x182, data=bytes(range(8)), is_extended_id=False))
        out.append(can.Message(arbitration_id=0x183, data=b"\x10\x00\x20\x00\x30\x00\x40\x00",
                               is_extended_id=False))
        if cycle % 2 == 0:
            out.append(can.Message(arbitration_id=0x202, data=b"\x00\x01\x00\x00", is_extended_id=False))
        if cycle % 5 == 0:
            out.append(can.Message(arbitration_id=0x702, data=b"\x05", is_extended_id=False))
            out.append(can.Message(arbitration_id=0x703, data=b"\x05", is_extended_id=False))
        cycle += 1
    return out[:n]


def _best_us(fn, count: int, runs: int) -> float:
    """CPU µs per item of the best of ``runs`` calls of ``fn`` (``count``
    items each): the thread's CPU time, which other load on the machine
    disturbs less than the wall time."""
    best = float("inf")
    for _ in range(runs):
        t0 = time.thread_time()
        fn()
        best = min(best, time.thread_time() - t0)
    return round(best / count * 1e6, 3)


def bench_decode(runs: int) -> dict:
    from can.interfaces.udp_multicast.utils import pack_message, unpack_message

    datagrams = [pack_message(m) for m in demo_frames(BATCH * 10)]
    replace = {"timestamp": 1.7e9}

    def theirs() -> None:
        for d in datagrams:
            unpack_message(d, replace=replace, check=True)

    result = {"python_can_us": _best_us(theirs, len(datagrams), runs)}
    try:
        from candiag.bus.drain import decode_datagram
    except ImportError:
        return result

    def ours() -> None:
        for d in datagrams:
            decode_datagram(d, 1.7e9)

    result["drain_us"] = _best_us(ours, len(datagrams), runs)
    return result


def bench_drain(runs: int) -> dict:
    from candiag.bus.drain import MulticastDrain, drain_for

    sender = can.Bus(interface="udp_multicast", channel=GROUP, port=PORT)
    bus = can.Bus(interface="udp_multicast", channel=GROUP, port=PORT)
    frames = demo_frames(BATCH)
    try:
        drain = drain_for(bus)
        assert isinstance(drain, MulticastDrain), type(drain)
        read = drain.read
        best = float("inf")
        for _ in range(runs * 20):
            for m in frames:
                sender.send(m)
            time.sleep(0.002)
            got = 0
            t0 = time.thread_time()
            while read() is not None:
                got += 1
            spent = time.thread_time() - t0
            assert got == BATCH, got
            best = min(best, spent)
        drain.close()
    finally:
        sender.shutdown()
        bus.shutdown()
    return {"frames_per_batch": BATCH, "read_us_per_frame": round(best / BATCH * 1e6, 3)}


def _router():
    model = load_model(ROBOT)
    monitor = Monitor(model)
    monitor.reset(0.0)
    return model, routers_for(model, monitor.logics)["can0"]


def bench_route(runs: int) -> dict:
    _model, router = _router()
    frames = demo_frames(BATCH * 100)
    route = router.route
    clock = [0.0]

    def loop() -> None:
        t = clock[0]
        for m in frames:
            t += 1 / 195
            route(t, m)
        clock[0] = t

    return {"route_us_per_frame": _best_us(loop, len(frames), runs)}


class _Bus:
    """A bus whose frames wait already: BATCH a batch, stamped over the
    last 200 ms as the demo's would be."""

    filters = None
    protocol = can.CanProtocol.CAN_20

    def __init__(self, frames: list[can.Message]) -> None:
        self.frames = frames
        self.pending: list[can.Message] = []

    def refill(self) -> None:
        start = time.time() - 0.2
        for i, m in enumerate(self.frames):
            m.timestamp = start + i * 0.2 / len(self.frames)
        self.pending = list(reversed(self.frames))

    def recv(self, timeout: float | None = None) -> can.Message | None:
        return self.pending.pop() if self.pending else None

    def shutdown(self) -> None:
        pass


class _Clock:
    """The source's monotonic clock: 200 ms on at each sleep (the frames'
    arrivals then follow on from batch to batch, as live)."""

    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


class _Stop:
    """The source's waker: counts the sleeps between batches, moves the
    clock on and refills the bus after each, stops the loop after
    ``batches``."""

    def __init__(self, source: FrameSource, bus: _Bus, clock: _Clock, batches: int) -> None:
        self.source, self.bus, self.clock, self.left = source, bus, clock, batches

    def sleep(self, seconds: float) -> bool:
        self.left -= 1
        if self.left <= 0:
            self.source._stop.set()
        self.clock.now += 0.2
        self.bus.refill()
        return False

    def wake(self) -> None:
        pass


class _NoRouter:
    """A router that routes nowhere: the loop alone."""

    def __init__(self, router) -> None:
        self.bus, self.watched_ids = router.bus, router.watched_ids

    def route(self, now: float, msg) -> None:
        pass


def bench_loop(runs: int, batches: int = 400) -> dict:
    model, router = _router()  # (one router: its observers' time goes on from run to run)
    bus = _Bus(demo_frames(BATCH))
    result = {}
    for name, routes_to in (("loop_us_per_frame", _NoRouter(router)),
                            ("loop_and_route_us_per_frame", router)):
        best = float("inf")
        clock = _Clock()  # (one for the runs, as the router is one)
        for _ in range(runs):
            source = FrameSource(model, "can0", routes_to, threading.Lock(),  # type: ignore[arg-type]
                                 clock=clock, factory=lambda **kw: bus, coalesce_s=0.2)
            source._wake = _Stop(source, bus, clock, batches)  # type: ignore[assignment]
            bus.refill()
            t0 = time.thread_time()
            source._run()
            best = min(best, time.thread_time() - t0)
        result[name] = round(best / (batches * BATCH) * 1e6, 3)
    return result


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=15)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    if os.environ.get(_IN_NETNS) != "1":
        sys.path.insert(0, str(ROOT / "tests"))
        import netns_helper

        env = dict(os.environ, **{netns_helper.NETNS_ENV: "1", _IN_NETNS: "1"})
        return subprocess.run(netns_helper.wrap([sys.executable, *sys.argv]), env=env).returncode
    result = {"decode": bench_decode(args.runs), "drain": bench_drain(args.runs),
              "route": bench_route(args.runs), "loop": bench_loop(args.runs)}
    print(json.dumps(result) if args.json else json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
