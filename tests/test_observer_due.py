"""Ticks skipped until an observer's ``due`` give exactly the transitions of
evaluating every observer on every tick (candiag/observers/base.py).

Two copies of the robot model's observers get the same random input (in
time, late, missing, babbling, wrong DLC, NMT changes, EMCY, error frames,
dead and stalled processes) and the same ticks; the reference copy is made
to evaluate on every tick. Any feed that forgets to bring ``due`` back, or
an evaluation that sets it too late, shows as a missing or late transition.
"""

from __future__ import annotations

import random
from pathlib import Path

import pytest

from candiag.model.loader import load_model
from candiag.observers import (Alive, BusState, Calls, Conditional, Emcy, Heartbeat,
                               MessageCounter, NodeGuard, Periodic, ProcessSample, SignalChange, SignalRange,
                               build_observers)
from candiag.observers.busstate import decode_error_frame
from candiag.observers.process import Progress, Threads

ROBOT = Path(__file__).resolve().parents[1] / "models" / "robot.yaml"
#: abs.dbc with an observer of each signal type, a guarded node, bounds
#: crossed both ways and a conditional that goes stale within its window
DUE = Path(__file__).resolve().parent / "models" / "due.yaml"

HEARTBEAT_CODES = (0x05, 0x05, 0x05, 0x05, 0x7F, 0x04, 0x00)
ERROR_IDS = (0x004, 0x040, 0x100, 0x008, 0x080)


def _feed(rng: random.Random, logics: list, now: float, step: int) -> None:
    """One random input for each observer that takes input at this step;
    the same ``rng`` state feeds both copies (called with a fresh Random
    of the same seed for each)."""
    for logic in logics:
        r = rng.random()
        if isinstance(logic, Periodic):
            if r < 0.45:
                logic.feed(now, 8 if rng.random() < 0.95 else 3)
        elif isinstance(logic, Conditional):
            key = rng.randrange(3)
            if r < 0.3:
                logic.trigger(now, key)
            elif r < 0.6:
                logic.respond(now, key if rng.random() < 0.5 else None)
        elif isinstance(logic, Calls):
            corr = rng.randrange(4)
            if r < 0.3:
                logic.request(now, corr)
            elif r < 0.55:
                logic.response(now, corr)
        elif isinstance(logic, Heartbeat):
            if r < 0.3:
                logic.feed(now, bytes([rng.choice(HEARTBEAT_CODES)]))
            elif r < 0.31:
                logic.feed(now, b"")  # malformed
            elif r > 0.995:  # a repair's reset: an unexpected boot-up is judged afresh
                logic.reset(now)
        elif isinstance(logic, Emcy):
            if r < 0.02:
                code = rng.choice((0x0000, 0x8130, 0x2310))
                logic.feed(now, code.to_bytes(2, "little") + bytes([1, 0, 0, 0, 0, 0]))
        elif isinstance(logic, BusState):
            if r < 0.6:
                logic.last_frame = now  # the router's own write
                if logic.bus_off_at is not None:
                    logic.frame(now)
            elif r < 0.64:
                can_id = rng.choice(ERROR_IDS)
                data = bytes([0, rng.choice((0x04, 0x10, 0x40, 0x00)), 0, 0, 0, 0, 0, 0])
                logic.error_frame(now, decode_error_frame(can_id, data))
            elif r < 0.65:
                logic.interface_down(now, rng.random() < 0.5)
        elif isinstance(logic, (SignalRange, SignalChange)):
            if r < 0.4:  # a value that often stays, sometimes leaves the range; a short frame
                raw = rng.choice((0, 640, 640, 640, 3200, 5000))
                logic.feed(now, _signal_bytes(logic.layout, raw) if rng.random() < 0.97 else b"")
            elif r > 0.99:  # a repair's reset: what latched is judged afresh
                logic.reset(now)
        elif isinstance(logic, MessageCounter):
            if r < 0.4:  # mostly in step, now and then a lost or repeated frame
                last = logic.previous or 1
                step = 1 if rng.random() < 0.93 else rng.choice((0, 2))
                logic.feed(now, _signal_bytes(logic.layout, _counted(logic, last, step)))
            elif r > 0.99:
                logic.reset(now)
        elif isinstance(logic, NodeGuard):
            if r < 0.25:
                logic.request(now)
            elif r < 0.5:  # mostly toggling, now and then a repeat or a state off the set
                toggle = (logic.toggle or 0) ^ (1 if rng.random() < 0.95 else 0)
                logic.reply(now, bytes([(toggle << 7) | rng.choice((0x05, 0x05, 0x05, 0x7F, 0x04))]))
        elif isinstance(logic, (Alive, Threads, Progress)) or hasattr(logic, "sampled_at"):
            if step % 4 == 0:  # the agent samples at a quarter of the tick rate
                if r < 0.05:
                    sample = None
                else:
                    pid = 100 if rng.random() < 0.97 else 200
                    cpu = step * 0.001 if rng.random() < 0.8 else 0.0
                    sample = ProcessSample(pid=pid, alive=rng.random() < 0.98,
                                           zombie=rng.random() < 0.01,
                                           threads=rng.choice((1, 2, 3, 3, 3)), cpu_s=cpu,
                                           rss_mb=rng.choice((10.0, 50.0, 500.0)))
                logic.feed(now, sample)


def _signal_bytes(layout, raw: int) -> bytes:
    """Eight bytes holding ``raw`` where the (little-endian) layout puts it."""
    assert layout["little_endian"]
    return (raw << layout["start"]).to_bytes(8, "little")


def _counted(logic: MessageCounter, last: int, step: int) -> int:
    for _ in range(step):
        last = logic._next(last) if logic._next(last) is not None else last
    return last


def _run(seed: int, reference: bool, steps: int = 1500, path: Path = ROBOT) -> tuple[list, int]:
    model = load_model(path)
    logics = list(build_observers(model).values())
    for logic in logics:
        logic.reset(0.0)
    rng = random.Random(seed)
    now, transitions, evaluations, tick_at = 0.0, [], 0, 0.0
    for step in range(steps):
        # sometimes long quiet spells, so that deadlines pass between ticks
        now += rng.choice((0.001, 0.005, 0.01, 0.025, 0.025, 0.05, 0.2)) if rng.random() < 0.97 \
            else rng.uniform(0.3, 1.5)
        _feed(rng, logics, now, step)
        if rng.random() < 0.4:
            continue  # more input before the next tick (the readers' batches)
        # a tick at a source's horizon may be before some of the input
        tick_at = max(tick_at, now + rng.choice((0.0, 0.003, 0.02, -0.004)))
        for logic in logics:
            if reference:
                logic.due = 0.0
            elif tick_at >= logic.due:
                evaluations += 1
            change = logic.tick(tick_at)
            if change is not None:  # and the tick that saw it: not only its time
                transitions.append((tick_at, change))
        now = max(now, tick_at)
    return transitions, evaluations


@pytest.mark.parametrize("seed", range(12))
def test_due_skipping_gives_the_transitions_of_full_evaluation(seed: int) -> None:
    expected, _ = _run(seed, reference=True)
    got, _ = _run(seed, reference=False)
    assert len(expected) > 20  # the input really makes the observers change
    assert got == expected


@pytest.mark.parametrize("seed", range(12))
def test_due_skipping_gives_the_transitions_of_full_evaluation_of_signal_and_guard_observers(
        seed: int) -> None:
    expected, _ = _run(seed, reference=True, path=DUE)
    got, _ = _run(seed, reference=False, path=DUE)
    for oid in ("wheel_range", "yaw_stuck", "brake_count", "sw_pages", "drive_guard", "can_threads",
                "can_memory", "status_after_cmd"):
        assert len([t for _, t in expected if t.observer == oid]) > 4, oid  # they really change
    assert got == expected


def test_due_skipping_skips_most_evaluations_of_a_healthy_robot() -> None:
    """Observers fed in time are looked at only near their deadlines."""
    model = load_model(ROBOT)
    logics = build_observers(model)
    periodic = [l for l in logics.values() if isinstance(l, Periodic)]
    for logic in periodic:
        logic.reset(0.0)
    evaluations = 0
    now = 0.0
    for step in range(400):  # 10 s at 40 ticks/s, an event every 50 ms
        now = step * 0.025
        if step % 2 == 0:
            for logic in periodic:
                logic.feed(now, logic.dlc)
        for logic in periodic:
            if now >= logic.due:
                evaluations += 1
            logic.tick(now)
    assert all(l.state.value == "ok" for l in periodic)
    # every tick would be 400 per observer; in time, far fewer
    assert evaluations < 0.4 * 400 * len(periodic)


def test_status_shows_the_detail_of_now_between_evaluations() -> None:
    model = load_model(ROBOT)
    logic = next(l for l in build_observers(model).values() if isinstance(l, Periodic))
    logic.reset(0.0)
    logic.feed(0.01, logic.dlc)
    logic.tick(0.02)
    assert logic.state.value == "ok"
    assert logic.tick(0.03) is None  # skipped: not due
    assert logic.status(0.05)["detail"] == "last 40 ms ago"
    assert logic.tick(0.04) is None  # a look at the status does not move due on


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("path", [ROBOT, DUE], ids=["robot", "bounds"])
def test_feed_samples_skips_only_feeds_that_change_nothing(seed: int, path: Path) -> None:
    """An ok observer passes over the sample it holds when fed it again
    (the process source returns an alive-only service's last sample between
    full reads): the transitions are those of taking every sample."""
    from candiag.agent.wiring import feed_samples, process_observers

    model = load_model(path)
    runs = []
    for skipping in (True, False):
        logics = build_observers(model)
        by_service = process_observers(model, logics)
        observers = [o for group in by_service.values() for o in group]
        for logic in observers:
            logic.reset(0.0)
        rng = random.Random(seed)
        last: dict[str, ProcessSample | None] = {}
        transitions, now = [], 0.0
        for step in range(1500):
            now += rng.choice((0.05, 0.1, 0.2, 0.2, 0.7))
            samples = {}
            for service in by_service:
                r = rng.random()
                if r < 0.6:
                    samples[service] = last.get(service)  # the same again (None too)
                elif r < 0.7:
                    samples[service] = None
                else:
                    samples[service] = ProcessSample(
                        pid=100 if rng.random() < 0.97 else 200, alive=rng.random() < 0.97,
                        zombie=rng.random() < 0.01, threads=rng.choice((2, 3, 3, 4)),
                        cpu_s=step * 0.001 if rng.random() < 0.8 else 0.0,
                        rss_mb=rng.choice((10.0, 50.0, 500.0)))
            last = samples
            if skipping:
                feed_samples(by_service, now, samples)
            else:
                for service, group in by_service.items():
                    for logic in group:
                        logic._update(now, samples[service])  # every sample, none passed over
            if rng.random() < 0.03:  # a repair's reset
                for logic in observers:
                    logic.reset(now)
            if rng.random() < 0.7:  # (a wake-up for a sample alone only samples)
                for logic in observers:
                    change = logic.tick(now)
                    if change is not None:
                        transitions.append((now, change))
        runs.append(transitions)
    assert len(runs[1]) > 20
    assert runs[0] == runs[1]
