"""The agent's loop at the edge (candiag.agent.runner): its schedule of
process samples and core ticks, on a real virtual bus with real time."""

from __future__ import annotations

import threading
import time
import uuid

import can
import pytest

from candiag.agent.core import Phase
from candiag.agent.runner import BEAT_STEP_S, Agent
from candiag.model import load_model

NODE = """
name: loop
buses:
  can0: {{interface: virtual, channel: {channel}, bitrate: 500000}}
nodes:
  drive: {{node_id: 2, bus: can0, heartbeat_ms: 50}}
observers:
  drive_heartbeat: {{type: heartbeat, node: drive, mandatory: true}}
"""


def test_while_all_is_well_the_core_ticks_at_idle_tick_and_sampling_keeps_its_period(tmp_path):
    """idle_tick_s 0.2 s, sample_s 0.1 s: a wake-up for a sample alone
    does not tick the core; two ticks while watching with nothing violated
    are idle_tick_s apart by the agent's clock (they were sample_s apart,
    the core's whole tick at every sample), on the loop's beat (but for
    the first, which may come sooner to put the loop on it)."""
    channel = f"loop-{uuid.uuid4().hex[:8]}"
    path = tmp_path / "loop.yaml"
    path.write_text(NODE.format(channel=channel))
    agent = Agent(load_model(path), event_log=tmp_path / "events.jsonl", socket_path=None,
                  log_dir=tmp_path / "logs", idle_tick_s=0.2, sample_s=0.1)
    ticks: list[tuple[float, bool]] = []
    samples: list[float] = []
    tick, sample = agent.core.tick, agent._sample

    def counted_tick(now):
        ticks.append((now, not agent.monitor.violated() and agent.core.phase is Phase.WATCHING))
        return tick(now)

    def counted_sample(now):
        samples.append(now)
        return sample(now)

    agent.core.tick, agent._sample = counted_tick, counted_sample
    sender = can.Bus(interface="virtual", channel=channel)
    stop = threading.Event()

    def heartbeats():  # the drive, operational
        while not stop.is_set():
            sender.send(can.Message(arbitration_id=0x702, data=[0x05], is_extended_id=False))
            stop.wait(0.02)

    beat = threading.Thread(target=heartbeats, daemon=True)
    beat.start()
    try:
        agent.run(duration_s=2.0)
    finally:
        stop.set()
        beat.join()
        sender.shutdown()
    calm = [t for (t, well), (_, well_before) in zip(ticks[1:], ticks) if well and well_before]
    assert len(calm) >= 2, ticks  # (the observer came up ok and stayed so)
    gaps = [b - a for (a, wa), (b, wb) in zip(ticks, ticks[1:]) if wa and wb]
    # (on the beat: a wake-up that came late shortens the gap after it by as much)
    assert min(gaps[1:]) >= 0.2 - 0.05, gaps
    assert sorted(gaps)[len(gaps) // 2] == pytest.approx(0.2, abs=0.01), gaps
    assert agent.loop_phase_s == BEAT_STEP_S  # after the one bus's reader
    beats = [(t - agent.loop_phase_s) % 0.2 for t, well in ticks[-4:] if well]
    assert all(b < 0.05 or b > 0.2 - 0.002 for b in beats), beats  # (a wake-up may come late)
    assert len(samples) >= len(ticks)
    sampled_gaps = [b - a for a, b in zip(samples, samples[1:])]
    assert min(sampled_gaps[1:]) >= 0.1 - 0.05, sampled_gaps
    assert sorted(sampled_gaps)[len(sampled_gaps) // 2] == pytest.approx(0.1, abs=0.005)
    assert len(samples) <= 2.0 / 0.1 + 2  # never more often than its period


SERVICE = """
name: ends
services:
  sleeper: {{run: [{python}, -c, "import time; time.sleep(60)"]}}
observers:
  sleeper_alive: {{type: alive, service: sleeper}}
"""


def test_the_end_of_a_service_wakes_the_loop_at_once_whatever_the_sample_period(tmp_path):
    """A service's end is told by its pidfd to the loop's sleep: with
    samples 30 s apart, the killed service is still seen violated at once
    (dry run: nothing is restarted), and its time is the sample's."""
    import os
    import signal
    import sys

    if not hasattr(os, "pidfd_open"):
        pytest.skip("no pidfd here: the loop samples every poll_sample_s instead")
    path = tmp_path / "ends.yaml"
    path.write_text(SERVICE.format(python=sys.executable))
    events: list[dict] = []
    agent = Agent(load_model(path), event_log=tmp_path / "events.jsonl", socket_path=None,
                  log_dir=tmp_path / "logs", launch=True, stop_on_exit=True, dry_run=True,
                  sample_s=30.0, poll_sample_s=30.0, on_event=events.append)
    runner = threading.Thread(target=agent.run, kwargs={"duration_s": 60.0}, daemon=True)
    runner.start()
    try:
        def state(verb: str) -> dict | None:
            return next((e for e in list(events) if e["event"] == verb
                         and e.get("observer") == "sleeper_alive"), None)

        deadline = time.monotonic() + 20
        while state("ok") is None and time.monotonic() < deadline:
            time.sleep(0.02)
        assert state("ok") is not None, events
        assert agent.processes.ends_seen_at_once
        os.kill(agent.supervisor.pid("sleeper"), signal.SIGKILL)
        killed = time.monotonic()
        while state("violated") is None and time.monotonic() < killed + 20:
            time.sleep(0.02)
        violated = state("violated")
        assert violated is not None, events  # not 30 s later, at the next sample
        assert violated["at"] - killed < 20.0
    finally:
        agent.stop()
        runner.join(30)
    assert not runner.is_alive()


def test_give_back_memory_returns_the_heap_that_start_up_freed():
    """What was freed below a block still in use stays resident until
    malloc_trim hands its pages back (glibc); give_back_memory does that."""
    import ctypes.util
    import sys

    import psutil

    from candiag.agent.runner import give_back_memory

    if not sys.platform.startswith("linux") or "libc" not in (ctypes.util.find_library("c") or ""):
        pytest.skip("glibc's malloc_trim is Linux's")
    me = psutil.Process()
    blocks = [bytes(2048) + bytes([i % 256]) for i in range(20000)]  # ~40 MB from malloc
    keep = blocks[-1]  # the heap's top stays in use: nothing is trimmed by free() alone
    del blocks
    before = me.memory_info().rss
    assert give_back_memory() is True
    after = me.memory_info().rss
    assert before - after > 10 * 2**20, (before, after)
    assert keep[-1] == 19999 % 256


TWO_BUSES = """
name: two
buses:
  can0: {{interface: virtual, channel: {channel}a, bitrate: 500000}}
  can1: {{interface: virtual, channel: {channel}b, bitrate: 500000}}
nodes:
  drive: {{node_id: 2, bus: can0, heartbeat_ms: 50}}
  arm: {{node_id: 3, bus: can1, heartbeat_ms: 50}}
observers:
  drive_heartbeat: {{type: heartbeat, node: drive, mandatory: true}}
  arm_heartbeat: {{type: heartbeat, node: arm, mandatory: true}}
"""


def test_each_reader_has_a_place_of_its_own_on_the_beat_and_the_loop_comes_after(tmp_path):
    """Two buses: their readers wake 3 ms apart on the beat (at one instant
    they would wait for each other's GIL), the loop after both."""
    path = tmp_path / "two.yaml"
    path.write_text(TWO_BUSES.format(channel=f"beat-{uuid.uuid4().hex[:8]}"))
    agent = Agent(load_model(path), event_log=tmp_path / "events.jsonl", socket_path=None,
                  log_dir=tmp_path / "logs")
    phases = sorted(source.beat_phase_s for source in agent.sources.values())
    assert phases == pytest.approx([0.0, BEAT_STEP_S])
    assert agent.loop_phase_s == pytest.approx(2 * BEAT_STEP_S)
    agent.log.close()
