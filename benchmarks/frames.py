"""The observer engine on frames: how many frames a second it judges.

1. Replay: 1,000,000 recorded frames (built in memory, as a log reader
   would yield them) through the robot model's bus-level observers plus 200
   more periodic frame observers, driven exactly as `candiag replay` drives
   them (ReplayEngine.feed). Side by side: a bare python-can receive loop on
   a virtual bus (the Python limit of getting frames at all), and the ratio.
2. Replay of a log file: 400,000 of those frames written with python-can's
   writers (candump .log, BLF, ASC), `candiag replay`'s path (reading with
   candiag.buslog, the engine, the summary) side by side with a bare
   `can.LogReader` loop over the same file, alternately, the best of three
   each; the ratio (goal <= 2), of the wall time and of the CPU time (which
   other load on the machine does not count). `--only logs` runs this part
   alone.
3. Live: a sender thread on a python-can virtual bus at a full 1 Mbit/s
   classic CAN load (about 8,500 frames/s) for a few seconds, our FrameSource
   + observers on the other end: frames lost and CPU of the receiving side
   (thread CPU time of the reader, in % of one core).
3. Scale on one robot: 1, 2 and 4 buses, each at a full 1 Mbit/s (8,500
   frames/s) with 50 periodic frame observers and a bus-state observer of
   its own, each its own FrameSource (the agent's batched reader); one
   sender thread feeds them all. Frames lost and the CPU of the readers
   and the observer ticks together, against 25 % of one core for four.

4. DBC: the router's cost per frame (ns) on a bus that names abs.dbc, with
   signal observers: frames of an id nobody watches (never decoded: the same
   cost as on a bus without the DBC, measured beside it), frames of a
   message only its cycle observer watches, and frames whose signals an
   observer decodes.

Usage: python benchmarks/frames.py [--frames N] [--log-frames N] [--live-s S] [--buses 1,2,4]
       [--only PART,...] [--json]   (parts: engine, logs, live, dbc, buses)
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import threading
import time
from pathlib import Path

import can

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from candiag.bus.source import FrameSource  # noqa: E402
from candiag.model import parse_model  # noqa: E402
from candiag.monitor import Monitor  # noqa: E402
from candiag.observers.frames import routers_for  # noqa: E402
from candiag.replay import ReplayEngine, read_log  # noqa: E402
from candiag.replay import replay as replay_frames  # noqa: E402

ROBOT = Path(__file__).resolve().parents[1] / "models" / "robot.yaml"
EXTRA = 200
#: ids of the extra frames: not any standard COB-ID of the robot's nodes 2 and 3
EXTRA_IDS = [i for i in range(0x100, 0x7FF) if i & 0x7F not in (2, 3)][:EXTRA]


def big_model(channel: str = "bench"):
    text = ROBOT.read_text().replace("channel: robot", f"channel: {channel}")
    text = text.replace("observers:\n", "observers:\n" + "".join(
        f"  extra{i}: {{type: periodic_frame, frame: x{i}, max_gap_ms: 1000}}\n" for i in range(EXTRA)), 1)
    text = text.replace("connections:\n", "connections:\n" + "".join(
        f"  x{i}: {{type: frame, from: aux, bus: can0, cob_id: {EXTRA_IDS[i]}}}\n" for i in range(EXTRA)), 1)
    text = text.replace("services:\n", "can_nodes:\n  aux: {bus: can0}\nservices:\n", 1)
    return parse_model(text, "robot+200", ROBOT.parent)


def recorded(n: int) -> list[can.Message]:
    """A robot-like bus: SYNC every 10 ms, two TPDOs after it, heartbeats
    every 100 ms, and the 200 extra ids filling the rest."""
    out = []
    t = 0.0
    step = 1.0 / 8500
    extra = 0
    for i in range(n):
        t += step
        k = i % 85
        if k == 0:
            msg = can.Message(arbitration_id=0x080, dlc=0, is_extended_id=False)
        elif k == 1:
            msg = can.Message(arbitration_id=0x182, data=b"\x01\x02\x03\x04\x05\x06\x07\x08", is_extended_id=False)
        elif k == 2:
            msg = can.Message(arbitration_id=0x183, data=b"\x01\x02\x03\x04", is_extended_id=False)
        elif k == 3 and i % 850 == 3:
            msg = can.Message(arbitration_id=0x702, data=b"\x05", is_extended_id=False)
        elif k == 4 and i % 850 == 4:
            msg = can.Message(arbitration_id=0x703, data=b"\x05", is_extended_id=False)
        else:
            msg = can.Message(arbitration_id=EXTRA_IDS[extra % EXTRA], data=b"\x00" * 8, is_extended_id=False)
            extra += 1
        msg.timestamp = t
        out.append(msg)
    return out


def bench_replay(n: int) -> dict:
    model = big_model()
    frames = recorded(n)
    engine = ReplayEngine(model)
    t0 = time.process_time()
    w0 = time.perf_counter()
    for msg in frames:
        engine.feed(msg)
    timeline = engine.finish()
    cpu = time.process_time() - t0
    wall = time.perf_counter() - w0
    violated = [e for e in timeline if e.event == "violated"]
    return {"frames": n, "observers": len(engine.monitor.logics), "cpu_s": round(cpu, 3),
            "frames_per_s": round(n / wall), "violations": len(violated)}


def bench_replay_log(n: int, suffix: str, runs: int = 3) -> dict:
    """candiag replay's path against a bare python-can LogReader loop on
    the same file (written by python-can), the best of ``runs`` each."""
    model = big_model()
    frames = recorded(n)
    for msg in frames:
        msg.timestamp += 1.7e9  # a wall-clock time, as a logger writes (BLF's header needs one)
    with tempfile.TemporaryDirectory() as tmp:
        path = str(Path(tmp) / f"bench{suffix}")
        with can.Logger(path) as logger:
            for msg in frames:
                logger.on_message_received(msg)
        del frames
        bare, ours, bare_cpu, ours_cpu = [], [], [], []
        for _ in range(runs):
            t0, c0 = time.perf_counter(), time.process_time()
            count = sum(1 for _ in can.LogReader(path))
            bare.append(time.perf_counter() - t0)
            bare_cpu.append(time.process_time() - c0)
            t0, c0 = time.perf_counter(), time.process_time()
            _, engine, error = replay_frames(model, read_log(path))
            engine.summary()
            ours.append(time.perf_counter() - t0)
            ours_cpu.append(time.process_time() - c0)
            assert error is None and engine.frames == count == n, (error, engine.frames, count)
    # the CPU time beside the wall time: on a shared machine the wall time
    # also counts the waits for a core that other processes hold
    return {"format": suffix, "frames": n, "bare_s": round(min(bare), 3), "replay_s": round(min(ours), 3),
            "ratio": round(min(ours) / min(bare), 2), "bare_cpu_s": round(min(bare_cpu), 3),
            "replay_cpu_s": round(min(ours_cpu), 3), "cpu_ratio": round(min(ours_cpu) / min(bare_cpu), 2)}


ABS_DBC = Path(__file__).resolve().parents[1] / "tests" / "data" / "abs.dbc"
DBC_OBSERVERS = """\
  range: {type: signal_range, frame: can0.BREMSE_33, signal: whlspeed_FL}
  stuck: {type: signal_change, frame: can0.BREMSE_33, signal: whlspeed_FR, within_ms: 500}
  count: {type: message_counter, frame: can0.BREMSE_53, signal: Bremse_53_cnt}
"""


def bench_dbc(n: int) -> dict:
    """ns per routed frame (the best of 5 runs of ``n``): an unwatched id
    without and with the DBC, a message watched by its cycle observer only,
    one whose signals two observers decode."""
    bus = f"buses: {{can0: {{interface: virtual, channel: bench, dbc: {ABS_DBC}}}}}\n"
    plain = parse_model("buses: {can0: {interface: virtual, channel: bench}}\n", "plain")
    with_dbc = parse_model(bus + "observers:\n" + DBC_OBSERVERS, "abs")

    def per_frame(model, msg: can.Message, runs: int = 5) -> float:
        """The best of ``runs`` runs (the least disturbed by other load)."""
        monitor = Monitor(model)
        monitor.reset(0.0)
        router = routers_for(model, monitor.logics)["can0"]
        best = float("inf")
        for run in range(runs):
            t0 = time.perf_counter()
            for i in range(run * n, (run + 1) * n):
                router.route(i * 1e-4, msg)
            best = min(best, time.perf_counter() - t0)
        return round(best / n * 1e9)

    unwatched = can.Message(arbitration_id=0x7F0, data=b"\x00" * 8, is_extended_id=False)
    cycle_only = can.Message(arbitration_id=0x140, data=b"\x00" * 8, is_extended_id=False)
    decoded = can.Message(arbitration_id=0x343, data=b"\x10\x27\x00\x00\x00\x00\x00\x00",
                          is_extended_id=False)
    return {"frames": n, "observers": len(with_dbc.observers),
            "unwatched_ns_without_dbc": per_frame(plain, unwatched),
            "unwatched_ns_with_dbc": per_frame(with_dbc, unwatched),
            "cycle_observer_only_ns": per_frame(with_dbc, cycle_only),
            "two_signals_decoded_ns": per_frame(with_dbc, decoded)}


def bench_bare(n: int) -> dict:
    """python-can alone: send on one virtual bus, receive on another."""
    chan = f"bare-{time.monotonic_ns()}"
    tx, rx = can.Bus(interface="virtual", channel=chan), can.Bus(interface="virtual", channel=chan)
    msg = can.Message(arbitration_id=0x300, data=b"\x00" * 8, is_extended_id=False)
    try:
        batch = 10_000
        got = 0
        t0 = time.perf_counter()
        while got < n:
            for _ in range(batch):
                tx.send(msg)
            for _ in range(batch):
                if rx.recv(timeout=1.0) is not None:
                    got += 1
        wall = time.perf_counter() - t0
    finally:
        tx.shutdown()
        rx.shutdown()
    return {"frames": got, "frames_per_s": round(got / wall)}


def _ticker(monitor: Monitor, lock: threading.Lock, stop: threading.Event) -> threading.Thread:
    """The agent loop's observer ticks at 100 Hz, in a thread, until ``stop``."""
    def tick() -> None:
        while not stop.is_set():
            with lock:
                monitor.tick(time.monotonic())
            stop.wait(0.01)

    thread = threading.Thread(target=tick)
    thread.start()
    return thread


def bench_live(seconds: float, rate: float = 8500.0, coalesce_s: float = 0.0) -> dict:
    channel = f"live-{time.monotonic_ns()}"
    model = big_model(channel)
    monitor = Monitor(model)
    router = routers_for(model, monitor.logics)["can0"]
    lock = threading.Lock()
    monitor.reset(time.monotonic())
    source = FrameSource(model, "can0", router, lock, coalesce_s=coalesce_s)
    source.start()
    tx = can.Bus(interface="virtual", channel=channel)
    frames = recorded(int(seconds * rate))
    time.sleep(0.2)
    stop = threading.Event()
    tick_thread = _ticker(monitor, lock, stop)
    reader = source._thread
    assert reader is not None
    reader_cpu0 = _thread_cpu(reader.native_id)
    ticker_cpu0 = _thread_cpu(tick_thread.native_id)
    proc0 = time.process_time()
    t0 = time.perf_counter()
    for i, msg in enumerate(frames):
        target = t0 + i / rate
        delay = target - time.perf_counter()
        if delay > 0.002:
            time.sleep(delay)
        tx.send(msg)
    sent_wall = time.perf_counter() - t0
    time.sleep(0.3)
    reader_cpu = _thread_cpu(reader.native_id) - reader_cpu0
    ticker_cpu = _thread_cpu(tick_thread.native_id) - ticker_cpu0
    stop.set()
    tick_thread.join()
    proc = time.process_time() - proc0
    received = router.stats.frames
    source.stop()
    tx.shutdown()
    return {"sent": len(frames), "received": received, "lost": len(frames) - received,
            "rate_fps": round(len(frames) / sent_wall), "coalesce_s": coalesce_s,
            "reader_cpu_percent": round(100 * reader_cpu / sent_wall, 1) if reader_cpu >= 0 else None,
            "ticker_cpu_percent": round(100 * ticker_cpu / sent_wall, 1) if ticker_cpu >= 0 else None,
            "source_and_observers_cpu_percent": round(100 * (reader_cpu + ticker_cpu) / sent_wall, 1),
            "process_cpu_percent_incl_sender": round(100 * proc / sent_wall, 1)}


PER_BUS = 50  # periodic frame observers on each bus of the multi-bus run


def buses_model(n: int, channel: str):
    """``n`` buses, each a full one of its own: PER_BUS periodic frames and a
    bus-state observer."""
    lines = ["name: buses", "buses:"]
    lines += [f"  can{b}: {{interface: virtual, channel: {channel}-{b}, bitrate: 1000000}}"
              for b in range(n)]
    lines += ["can_nodes:"] + [f"  aux{b}: {{bus: can{b}}}" for b in range(n)]
    lines += ["connections:"] + [
        f"  x{b}_{i}: {{type: frame, from: aux{b}, bus: can{b}, cob_id: {EXTRA_IDS[i]}}}"
        for b in range(n) for i in range(PER_BUS)]
    lines += ["observers:"] + [
        f"  p{b}_{i}: {{type: periodic_frame, frame: x{b}_{i}, max_gap_ms: 1000}}"
        for b in range(n) for i in range(PER_BUS)]
    lines += [f"  state{b}: {{type: bus_state, bus: can{b}}}" for b in range(n)]
    return parse_model("\n".join(lines) + "\n", f"{n} buses", ROBOT.parent)


def bench_buses(n: int, seconds: float, rate: float = 8500.0, coalesce_s: float = 0.1) -> dict:
    """``n`` buses at ``rate`` frames/s each, through the agent's readers."""
    channel = f"buses-{time.monotonic_ns()}"
    model = buses_model(n, channel)
    monitor = Monitor(model)
    routers = routers_for(model, monitor.logics)
    lock = threading.Lock()
    monitor.reset(time.monotonic())
    sources = [FrameSource(model, f"can{b}", routers[f"can{b}"], lock, coalesce_s=coalesce_s)
               for b in range(n)]
    for source in sources:
        source.start()
    txs = [can.Bus(interface="virtual", channel=f"{channel}-{b}") for b in range(n)]
    msgs = [can.Message(arbitration_id=EXTRA_IDS[i], data=b"\x00" * 8, is_extended_id=False)
            for i in range(PER_BUS)]
    time.sleep(0.2)
    stop = threading.Event()
    tick_thread = _ticker(monitor, lock, stop)
    readers = [s._thread.native_id for s in sources if s._thread is not None]
    cpu0 = [_thread_cpu(t) for t in readers] + [_thread_cpu(tick_thread.native_id)]
    total = int(seconds * rate * n)
    t0 = time.perf_counter()
    for i in range(total):
        target = t0 + i / (rate * n)
        delay = target - time.perf_counter()
        if delay > 0.002:
            time.sleep(delay)
        txs[i % n].send(msgs[(i // n) % PER_BUS])
    sent_wall = time.perf_counter() - t0
    time.sleep(0.3)
    cpu1 = [_thread_cpu(t) for t in readers] + [_thread_cpu(tick_thread.native_id)]
    stop.set()
    tick_thread.join()
    received = sum(r.stats.frames for r in routers.values())
    for source in sources:
        source.stop()
    for tx in txs:
        tx.shutdown()
    used = sum(b - a for a, b in zip(cpu0, cpu1))
    return {"buses": n, "sent": total, "received": received, "lost": total - received,
            "rate_fps_per_bus": round(total / sent_wall / n),
            "observers": len(monitor.logics),
            "readers_and_ticks_cpu_percent": round(100 * used / sent_wall, 1),
            "ticks_cpu_percent": round(100 * (cpu1[-1] - cpu0[-1]) / sent_wall, 1)}


def _thread_cpu(tid: int | None) -> float:
    """CPU seconds of one thread (Linux /proc); -1 where unknown."""
    try:
        with open(f"/proc/self/task/{tid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        ticks = int(fields[11]) + int(fields[12])
        import os

        return ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return -1.0


PARTS = ("engine", "logs", "live", "dbc", "buses")
LOG_FORMATS = (".log", ".blf", ".asc")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=1_000_000)
    parser.add_argument("--log-frames", type=int, default=400_000)
    parser.add_argument("--live-s", type=float, default=5.0)
    parser.add_argument("--buses", default="1,2,4", help="bus counts of the scale run ('' skips)")
    parser.add_argument("--only", default=",".join(PARTS),
                        help=f"the parts to run, comma-separated (default: all: {','.join(PARTS)})")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    only = set(args.only.split(","))
    if not only <= set(PARTS):
        parser.error(f"--only {args.only}: expected parts of {','.join(PARTS)}")
    result: dict = {}
    if "engine" in only:
        result["replay"] = bench_replay(args.frames)
        result["bare_python_can"] = bench_bare(min(args.frames, 300_000))
        result["ratio_engine_to_bare"] = round(result["replay"]["frames_per_s"]
                                               / result["bare_python_can"]["frames_per_s"], 2)
    if "logs" in only:
        result["replay_logs"] = [bench_replay_log(args.log_frames, suffix) for suffix in LOG_FORMATS]
    if "live" in only:
        result["live"] = bench_live(args.live_s)
        result["live_batched"] = bench_live(args.live_s, coalesce_s=0.1)  # the agent's frame reader
    if "dbc" in only:
        result["dbc"] = bench_dbc(min(args.frames, 100_000))
    if "buses" in only:
        result["buses"] = [bench_buses(int(n), args.live_s) for n in args.buses.split(",") if n]
    if args.json:
        print(json.dumps(result))
        return 0
    _print(result)
    return 0


def _print(result: dict) -> None:
    if "replay" in result:
        replay, bare = result["replay"], result["bare_python_can"]
        print(f"replay engine: {replay['frames']} frames through {replay['observers']} observers: "
              f"{replay['frames_per_s']:,} frames/s (goal >= 200,000)  "
              f"[{'pass' if replay['frames_per_s'] >= 200_000 else 'FAIL'}]")
        print(f"bare python-can virtual send+recv loop: {bare['frames_per_s']:,} frames/s; "
              f"engine/bare = {result['ratio_engine_to_bare']}")
    for log in result.get("replay_logs", ()):
        print(f"replay of a {log['format']} file of {log['frames']:,} frames: {log['replay_s']} s, a bare "
              f"can.LogReader loop {log['bare_s']} s: replay/bare = {log['ratio']}  (goal <= 2)  "
              f"[{'pass' if log['ratio'] <= 2 else 'FAIL'}]; CPU time {log['replay_cpu_s']} s against "
              f"{log['bare_cpu_s']} s: {log['cpu_ratio']}")
    runs = [(result[key], how) for key, how in (("live", "a wake-up per frame"),
                                                ("live_batched", "batches, 100 ms apart at most (the agent's)"))
            if key in result]
    for run, how in runs:
        print(f"live at {run['rate_fps']:,} frames/s on a virtual bus, {how}: sent {run['sent']}, "
              f"received {run['received']}, lost {run['lost']} (goal 0)  "
              f"[{'pass' if run['lost'] == 0 else 'FAIL'}]")
        both = run["source_and_observers_cpu_percent"]
        print(f"  source + observers: {both} % of one core (goal < 15)  "
              f"[{'pass' if both < 15 else 'FAIL'}]: reader thread (receive, route, feed) "
              f"{run['reader_cpu_percent']} %, observer ticks (100 Hz) {run['ticker_cpu_percent']} %; "
              f"whole process incl. the sender: {run['process_cpu_percent_incl_sender']} %")
    dbc = result.get("dbc")
    if dbc is not None:
        print(f"DBC (abs.dbc, {dbc['observers']} observers), router ns per frame: unwatched id "
              f"{dbc['unwatched_ns_without_dbc']} without the DBC, {dbc['unwatched_ns_with_dbc']} with it; "
              f"a message its cycle observer alone watches {dbc['cycle_observer_only_ns']}; "
              f"one with two signals decoded {dbc['two_signals_decoded_ns']}")
    for run in result.get("buses", ()):
        goal = "" if run["buses"] != 4 else (
            f" (goal < 25)  [{'pass' if run['readers_and_ticks_cpu_percent'] < 25 else 'FAIL'}]")
        print(f"{run['buses']} bus(es) at {run['rate_fps_per_bus']:,} frames/s each, "
              f"{run['observers']} observers: lost {run['lost']} of {run['sent']} "
              f"[{'pass' if run['lost'] == 0 else 'FAIL'}]; readers + ticks "
              f"{run['readers_and_ticks_cpu_percent']} % of one core{goal} "
              f"(ticks {run['ticks_cpu_percent']} %)")


if __name__ == "__main__":
    sys.exit(main())
