"""The agent's loop at the edge (candiag.agent.runner): its schedule of
process samples and core ticks, on a real virtual bus with real time."""

from __future__ import annotations

import threading
import time
import uuid

import can

from candiag.agent.core import Phase
from candiag.agent.runner import Agent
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
    the core's whole tick at every sample)."""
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
    assert min(gaps) >= 0.2 - 0.002, gaps
    assert len(samples) >= len(ticks)
    sampled_gaps = [b - a for a, b in zip(samples, samples[1:])]
    assert min(sampled_gaps) >= 0.1 - 0.002
