"""Frames beside a producer's cadence (observers/cadence.py): another
transmitter on a model id told from the producer's own babbling, and what
that does to the diagnosis (issue 11: a foreign transmitter must cost no
repair of the healthy producer)."""

from __future__ import annotations

import random
from pathlib import Path

import pytest

from candiag.diagnosis import Kernel
from candiag.model.loader import load_model
from candiag.model.types import ObserverState, ObserverType
from candiag.observers import ForeignFrames
from candiag.observers.cadence import LEARN_GIVE_UP, WINDOW_SLOTS

ROBOT = Path(__file__).resolve().parents[1] / "models" / "robot.yaml"
OK, VIOLATED, UNKNOWN = ObserverState.OK, ObserverState.VIOLATED, ObserverState.UNKNOWN
PERIOD = 0.02  # the robot's SYNC


@pytest.fixture(scope="module")
def model():
    return load_model(ROBOT)


def _run(model, frames: list[float], observer: str = "sync.foreign", every_tick: bool = True,
         tick_s: float = 0.01, heartbeats: list[tuple[float, bytes]] = (),
         logic: ForeignFrames | None = None) -> list[tuple[float, ObserverState, str]]:
    """Feeds ``frames`` (times) and the producing node's ``heartbeats``
    (time, data) in order, ticking every ``tick_s`` between them and for a
    while after the last; the transitions as (at, state, detail).
    ``logic``: the observer to feed (else a new one of ``observer``)."""
    logic = logic or ForeignFrames(model.observers[observer])
    logic.reset(0.0)
    out, tick = [], 0.0

    def tick_until(end: float) -> None:
        nonlocal tick
        while tick + tick_s <= end:
            tick += tick_s
            if every_tick:
                logic.due = 0.0
            change = logic.tick(tick)
            if change is not None:
                out.append((change.at, change.state, change.detail))

    for at, data in sorted([(t, None) for t in frames] + list(heartbeats), key=lambda e: e[0]):
        tick_until(at)
        if data is None:
            logic.feed(at)
        else:
            logic.heartbeat(at, data)
    tick_until(tick + 2 * WINDOW_SLOTS * PERIOD + tick_s)
    return out


def _producer(rng: random.Random, seconds: float, jitter_s: float = 0.0003, period: float = PERIOD,
              start: float = 0.0) -> list[float]:
    return [start + i * period + rng.gauss(0.0, jitter_s) for i in range(1, int(seconds / period))]


def _states(transitions) -> list[ObserverState]:
    return [state for _, state, _ in transitions]


def test_the_robot_model_gives_each_rate_bounded_frame_observer_a_twin_on_the_foreign_transmitter(model):
    twins = {oid: o for oid, o in model.observers.items() if o.type is ObserverType.FOREIGN_FRAMES}
    # sync and drive_tpdo1_rate have a min_gap_ms; sonar_tpdo1 has none
    assert sorted(twins) == ["drive_tpdo1_rate.foreign", "sync.foreign"]
    assert twins["sync.foreign"].component == "can0.foreign"
    assert twins["sync.foreign"].params["frame"] == "SYNC"
    assert twins["sync.foreign"].connection is None  # its violation blames the foreign transmitter only


def test_a_steady_producer_is_ok_once_its_cadence_is_learned(model):
    transitions = _run(model, _producer(random.Random(1), 30.0))
    assert _states(transitions) == [OK]
    assert transitions[0][0] < 0.3  # nine frames
    assert "cadence of 20 ms" in transitions[0][2]


@pytest.mark.parametrize("late, jitter_s", [(0.05, 0.0003), (0.2, 0.001), (0.4, 0.003)])
def test_a_jittery_producer_late_now_and_then_stays_ok_for_minutes(model, late, jitter_s):
    for seed in range(3):
        rng = random.Random(seed)
        frames = [t + (rng.uniform(0.002, 0.03) if rng.random() < late else 0.0)
                  for t in _producer(rng, 60.0, jitter_s=jitter_s)]
        assert _states(_run(model, frames, tick_s=0.1)) == [OK], (seed, late, jitter_s)


def test_late_frames_of_a_loaded_machine_are_no_evidence(model):
    rng = random.Random(2)
    frames = [t + (rng.uniform(0.004, 0.015) if rng.random() < 0.1 else 0.0)
              for t in _producer(rng, 60.0, jitter_s=0.0008)]
    assert VIOLATED not in _states(_run(model, frames))


def test_another_transmitter_at_the_producers_rate_is_seen_and_ends_with_it(model):
    rng = random.Random(3)
    foreign = [5.0037 + i * 0.01003 for i in range(500)]  # 100 Hz, its own clock, 5-10 s
    transitions = _run(model, _producer(rng, 20.0) + foreign)
    assert _states(transitions) == [OK, UNKNOWN, VIOLATED, OK]
    at, _, detail = transitions[2]
    assert 5.0 < at < 5.0 + (WINDOW_SLOTS + 5) * PERIOD  # once a window showed the cadence held
    assert "another transmitter" in detail
    assert 10.0 < transitions[3][0] <= 10.0 + WINDOW_SLOTS * PERIOD + 0.05


@pytest.mark.parametrize("rate_hz", [15.0, 25.0, 100.0, 150.0])
def test_another_transmitter_at_rates_up_to_a_few_times_the_producers_is_evidence(model, rate_hz):
    rng = random.Random(int(rate_hz))
    foreign = [5.0 + rng.uniform(0, 0.01) + i / rate_hz for i in range(int(5 * rate_hz))]
    assert VIOLATED in _states(_run(model, _producer(rng, 15.0) + foreign))


@pytest.mark.parametrize("longest_gap_s, jitter_s", [(0.004, 0.0003), (0.008, 0.0003), (0.02, 0.0003),
                                                    (0.004, 0.002), (0.008, 0.002)])
def test_the_producer_babbling_is_never_blamed_on_another(model, longest_gap_s, jitter_s):
    """Its timer gone wild: frames at random, 0.5 ms to ``longest_gap_s``
    apart, instead of its cadence (no frame is its own: there is no
    cadence left)."""
    for seed in range(5):
        rng = random.Random(seed)
        frames = _producer(rng, 6.0, jitter_s=jitter_s)  # (a wide jitter: slots hit by chance more)
        t = frames[-1]
        for _ in range(int(8.0 / (longest_gap_s / 2))):
            t += rng.uniform(0.0005, longest_gap_s)
            frames.append(t)
        assert VIOLATED not in _states(_run(model, frames)), seed


def test_a_flood_on_the_id_is_too_dense_to_tell_and_its_end_is_no_evidence(model):
    rng = random.Random(5)
    flood = [5.0 + i * 0.0005 for i in range(10000)]  # 2,000 frames/s for 5 s
    transitions = _run(model, _producer(rng, 15.0) + flood)
    assert VIOLATED not in _states(transitions)
    assert UNKNOWN in _states(transitions) and _states(transitions)[-1] is OK


def test_a_cadence_that_jumped_is_found_again_for_the_next_transmitter(model):
    """The producer restarted within a period or two, half a period off its
    old slots: every frame falls between them (misses and extras alike, no
    evidence), and the slots lock on it again, so that another transmitter
    later is still told apart."""
    rng = random.Random(9)
    frames = _producer(rng, 3.0) + _producer(rng, 12.0, start=3.0 + 0.5 * PERIOD)
    frames += [8.0037 + i * 0.01003 for i in range(200)]
    transitions = _run(model, [t for t in frames if not 2.99 < t < 3.03])
    assert _states(transitions) == [OK, UNKNOWN, VIOLATED, OK], transitions


def _time_not_violated(transitions, start: float, end: float) -> float:
    state = VIOLATED if [s for at, s, _ in transitions if at <= start][-1:] == [VIOLATED] else OK
    since, total = start, 0.0
    for at, new, _ in transitions:
        if start < at < end:
            total += (at - since) if state is not VIOLATED else 0.0
            state, since = new, at
    return total + ((end - since) if state is not VIOLATED else 0.0)


def test_a_cadence_lost_among_anothers_frames_is_found_again(model):
    """The producer's cadence shifts (its timer restarted) while another
    transmitter sends: every slot misses, and the frames beside are no
    fewer than the misses; the slots find the cadence where it went, so
    the evidence is back within a window or two, not after seconds."""
    slow = 0
    for seed in range(10):
        rng = random.Random(seed)
        shift = rng.uniform(0.1, 0.9) * PERIOD
        frames = _producer(rng, 6.0) + _producer(rng, 14.0, start=6.0 + shift)
        frames = [t for t in frames if not 5.99 < t < 6.02]
        offset = rng.uniform(0, 0.01)
        frames += [5.0 + offset + i * 0.01 * (1 + rng.uniform(-1e-3, 1e-3)) for i in range(800)]
        slow += _time_not_violated(_run(model, frames), 6.0, 13.0) > 2.0
    assert slow <= 1


PRE_OP, OPERATIONAL = bytes([0x7F]), bytes([0x05])


def test_the_drives_pdo_twin_knows_the_nmt_states_it_never_sends_a_pdo_in(model):
    params = model.observers["drive_tpdo1_rate.foreign"].params
    assert params["node"] == "drive"
    assert set(params["silent_in"]) == {"bootup", "stopped", "pre_operational"}
    assert "node" not in model.observers["sync.foreign"].params  # SYNC is the CAN service's


def test_frames_on_a_pdo_id_between_two_pre_operational_heartbeats_are_anothers(model):
    """CiA 301: no PDO outside operational. The drive reset (pre-operational,
    its TPDOs stopped) while another transmitter goes on at its id."""
    rng = random.Random(11)
    frames = _producer(rng, 5.0)
    heartbeats = [(t / 10, OPERATIONAL) for t in range(1, 51)]
    heartbeats += [(5.0 + t / 10, PRE_OP) for t in range(1, 60)]  # pre-op from 5 s on
    foreign = [5.33 + i * 0.05 for i in range(20)]  # 20 frames/s: too few for the cadence alone
    transitions = _run(model, frames + foreign, "drive_tpdo1_rate.foreign", heartbeats=heartbeats)
    violated = [(at, detail) for at, state, detail in transitions if state is VIOLATED]
    assert violated, transitions
    at, detail = violated[0]
    assert 5.4 <= at <= 5.5 and "while drive was pre_operational" in detail  # at the second heartbeat
    assert _states(transitions)[-1] is OK  # a window after the last


def test_pdos_before_the_heartbeat_that_says_operational_are_the_nodes(model):
    """The master's NMT start: the node sends PDOs at once, its heartbeat
    says operational only at its next one. Frames after a pre-operational
    heartbeat and before an operational one are no evidence."""
    rng = random.Random(12)
    heartbeats = [(t / 10, PRE_OP) for t in range(1, 20)] + [(2.0 + t / 10, OPERATIONAL) for t in range(30)]
    frames = _producer(rng, 5.0, start=1.93)  # started between the heartbeats of 1.9 and 2.0 s
    assert VIOLATED not in _states(_run(model, frames, "drive_tpdo1_rate.foreign", heartbeats=heartbeats))


def test_an_irregular_stream_is_not_judged_and_says_so(model):
    rng = random.Random(6)
    t, frames = 0.0, []
    for _ in range(LEARN_GIVE_UP + 10):
        t += rng.uniform(0.006, 0.06)
        frames.append(t)
    transitions = _run(model, frames)
    assert _states(transitions) == [OK]
    assert "not judged" in transitions[0][2]


def test_a_silence_then_a_new_phase_is_learned_again_without_evidence(model):
    rng = random.Random(7)
    frames = _producer(rng, 5.0) + _producer(rng, 5.0, start=6.0113)  # restarted 1 s later
    assert VIOLATED not in _states(_run(model, frames))


def test_a_producer_sending_twice_a_period_on_time_reads_as_another_transmitter(model):
    """The documented limit: no timing tells these apart (it is reported
    then, since the foreign transmitter is never restarted)."""
    rng = random.Random(8)
    frames = _producer(rng, 12.0)
    frames += [t + PERIOD / 2 for t in frames if 6.0 < t < 9.0]
    assert VIOLATED in _states(_run(model, frames))


@pytest.mark.parametrize("seed", range(6))
def test_due_skipping_gives_the_transitions_of_evaluating_at_every_tick(model, seed):
    rng = random.Random(seed)
    frames = _producer(rng, 20.0, jitter_s=rng.choice((0.0002, 0.001)))
    for _ in range(rng.randrange(1, 4)):  # bursts of others, late frames, silences
        start = rng.uniform(1.0, 18.0)
        kind = rng.randrange(3)
        if kind == 0:
            frames += [start + i / rng.choice((30.0, 100.0, 2000.0)) for i in range(rng.randrange(5, 400))]
        elif kind == 1:
            frames = [t + 0.012 if start < t < start + 1 and rng.random() < 0.2 else t for t in frames]
        else:
            frames = [t for t in frames if not start < t < start + rng.uniform(0.05, 0.5)]
    tick = rng.choice((0.01, 0.05, 0.1))
    assert _run(model, frames, tick_s=tick) == _run(model, frames, every_tick=False, tick_s=tick)


def test_the_twin_makes_the_foreign_transmitter_the_only_diagnosis(model):
    """Babbling SYNC beside its intact cadence: not the CAN service, its
    consumers or the bus, but a transmitter the model does not name."""
    kernel = Kernel(model)
    rest = [o for o in model.observers if o not in ("sync", "sync.foreign")]
    first = kernel.diagnose(kernel.observations(violated=["sync", "sync.foreign"], ok=rest)).first()
    assert first.components == ("can0.foreign",)
    # without the twin's evidence (a flood too dense to tell: unknown) the
    # producer ranks first, as before, and the foreign transmitter next
    result = kernel.diagnose(kernel.observations(violated=["sync"], ok=rest))
    assert [d.components for d in result.diagnoses(2)] == [("CAN",), ("can0.foreign",)]


def test_the_written_out_bounds_are_the_min_and_max_they_stand_for():
    """The slot's tolerance, the hit band and the period's clamp (written
    out with comparisons on the hot path) give exactly what min and max do,
    ties, zeros and NaN included."""
    from candiag.observers.cadence import (HIT_MARGIN_S, HIT_MIN_S, TOL_MARGIN_S, TOL_MIN_S,
                                           _hit_band, _tolerance)

    rng = random.Random(3)
    values = [0.0, -0.0, 1e-4, 1.25e-4, 1e-3, 0.02, 0.1, float("nan"), float("inf")]
    values += [rng.uniform(0, 0.01) for _ in range(200)] + [rng.uniform(0, 0.2) for _ in range(200)]
    for period in [None, *values[:60]]:
        for jitter in values:
            tol = min((period or 0.0) / 4, max(TOL_MIN_S, 4 * jitter + TOL_MARGIN_S))
            band = min(tol, max(HIT_MIN_S, 3 * jitter + HIT_MARGIN_S))
            assert repr(_tolerance(period, jitter)) == repr(tol), (period, jitter)
            assert repr(_hit_band(tol, jitter)) == repr(band), (period, jitter)


def test_the_feed_follows_the_producers_clock_within_its_bounds(model):
    """A producer whose clock speeds up slowly, to 7 % fast: the slots
    follow it by each hit, but only to PERIOD_RANGE (5 %) of the learned
    period."""
    from candiag.observers.cadence import PERIOD_RANGE

    logic = ForeignFrames(model.observers["sync.foreign"])
    logic.reset(0.0)
    t = 0.0
    for _ in range(20):
        t += PERIOD
        logic.feed(t)
    learned = logic.learned
    assert learned == pytest.approx(PERIOD)
    shortest = learned
    for k in range(3000):
        t += PERIOD * (1 - 0.07 * k / 3000)
        logic.feed(t)
        shortest = min(shortest, logic.period)
    assert shortest == learned * (1 - PERIOD_RANGE)


def _pdo_times(path: Path) -> list[float]:
    import can

    return [m.timestamp for m in can.ASCReader(str(path)) if m.arbitration_id == 0x182]


@pytest.mark.parametrize("first", range(5))
def test_the_period_is_learned_without_a_late_frame_at_either_end_of_the_gaps(model, first):
    """The robot's SYNC, and the drive's PDO after it, comes 2 ms late
    every fifth period (and the next one early): wherever the eight gaps
    that teach the period start, it is 20 ms, not 20 +- 2/8 ms (a slot
    that drifts a quarter millisecond a period leaves the producer's band
    within a few while another's frames keep it from following)."""
    frames = [i * PERIOD + (0.002 if (i + first) % 5 == 0 else 0.0) for i in range(1, 40)]
    logic = ForeignFrames(model.observers["drive_tpdo1_rate.foreign"])
    logic.reset(0.0)
    for t in frames:
        logic.feed(t)
    assert logic.learned == pytest.approx(PERIOD, abs=0.0001)


def test_a_foreign_transmitter_recorded_on_the_demo_robot_is_told_at_once_and_without_flapping(model):
    """tests/data/foreign-tpdo-robot.asc: the demo robot's SYNC and the
    drive's TPDO1 with another transmitter at 100 Hz on the TPDO's id for
    5 s (benchmarks/faults.py foreign-tpdo, recorded with --keep), its
    frames some 0.7 ms after the drive's, in the slot's window. The twin
    learned 20.5 ms there and held the slots still through the collision:
    it took 3.5 s to decide, and a diagnosis in between, the twin
    undecided, reset the healthy drive. Now it decides once a window of
    slots has passed, and stays violated while the transmitter goes on."""
    frames = _pdo_times(Path(__file__).parent / "data" / "foreign-tpdo-robot.asc")
    assert frames[0] < 0.01  # (the recording's times count from its start, as _run's ticks)
    logic = ForeignFrames(model.observers["drive_tpdo1_rate.foreign"])
    transitions = _run(model, frames, logic=logic)
    assert _states(transitions)[:3] == [OK, UNKNOWN, VIOLATED]
    deciding, violated = transitions[1][0], transitions[2][0]
    assert violated - deciding < (WINDOW_SLOTS + 10) * PERIOD
    assert logic.learned == pytest.approx(PERIOD, abs=0.0002)
    until = deciding + 4.0  # (the transmitter's 5 s end some 4.7 s after it began to decide)
    assert all(at > until for at, _, _ in transitions[3:])  # violated all the while
