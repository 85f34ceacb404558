"""Observers' logic with a fake clock and scripted frames: no bus, no
sleeping."""

from __future__ import annotations

import textwrap
from types import MappingProxyType

import can
import pytest

from candiag.model import parse_model
from candiag.model.types import Observer, ObserverState, ObserverType
from candiag.monitor import Monitor
from candiag.observers import (
    Alive, BusState, Calls, Conditional, Emcy, Heartbeat, Memory, Periodic, ProcessSample, Progress,
    Threads, decode_emcy, decode_error_frame,
)
from candiag.observers.frames import FrameRouter, FrameStats

OK, VIOLATED, UNKNOWN = ObserverState.OK, ObserverState.VIOLATED, ObserverState.UNKNOWN


def spec(otype, **params):
    return Observer("o", otype, connection="c", params=MappingProxyType(params))


def test_periodic_unknown_then_ok_then_violated_at_the_deadline():
    o = Periodic(spec(ObserverType.PERIODIC_EVENT, max_gap_ms=150))
    o.reset(10.0)
    assert o.tick(10.1) is None and o.state is UNKNOWN
    o.feed(10.12)
    change = o.tick(10.13)
    assert change.state is OK
    o.feed(10.2)
    assert o.tick(10.34) is None  # 140 ms after the last: fine
    change = o.tick(10.5)
    assert change.state is VIOLATED and change.at == pytest.approx(10.35)
    assert "no event for 300 ms (max 150 ms)" == o.detail


def test_periodic_never_seen_is_violated_after_one_window():
    o = Periodic(spec(ObserverType.PERIODIC_FRAME, max_gap_ms=100), "frame")
    o.reset(0.0)
    change = o.tick(0.25)
    assert change.state is VIOLATED and change.at == pytest.approx(0.1)
    assert o.detail == "no frame within 100 ms"


def test_periodic_babbling_and_dlc():
    o = Periodic(spec(ObserverType.PERIODIC_FRAME, max_gap_ms=100, min_gap_ms=10, dlc=8), "frame")
    o.reset(0.0)
    t = 0.0
    for _ in range(10):
        t += 0.02
        o.feed(t, 8)
    assert o.tick(t).state is OK
    for _ in range(20):  # a babbling node: every millisecond
        t += 0.001
        o.feed(t, 8)
    assert o.tick(t).state is VIOLATED and o.detail.startswith("babbling")
    for _ in range(20):
        t += 0.02
        o.feed(t, 8)
    assert o.tick(t).state is OK
    o.feed(t + 0.02, 3)
    assert o.tick(t + 0.02).state is VIOLATED and o.detail == "DLC 3, expected 8"
    assert o.gaps()["count"] == 51


def test_conditional_within_and_late():
    o = Conditional(spec(ObserverType.CONDITIONAL_EVENT, within_ms=200, after="ObjectMeasurement"))
    o.reset(0.0)
    assert o.tick(1.0) is None and o.state is UNKNOWN  # no trigger: nothing to judge
    o.trigger(1.0)
    o.respond(1.05)
    assert o.tick(1.06).state is OK
    o.trigger(2.0)
    change = o.tick(2.5)
    assert change.state is VIOLATED and change.at == pytest.approx(2.2)
    o.respond(2.6)  # late answer: still violated
    o.tick(2.61)
    assert o.state is VIOLATED and o.detail == "event 600 ms after ObjectMeasurement (max 200 ms)"
    o.trigger(3.0)
    o.respond(3.01)
    assert o.tick(3.02).state is OK


def test_conditional_pairs_by_key():
    o = Conditional(spec(ObserverType.CONDITIONAL_FRAME, within_ms=50, after="req"), "frame")
    o.reset(0.0)
    o.trigger(1.0, (0x17, 0x10, 0))
    o.trigger(1.0, (0x00, 0x10, 0))
    o.respond(1.01, (0x17, 0x10, 0))
    o.respond(1.01, (0x99, 0x99, 0))  # answers nothing pending
    assert o.tick(1.1).state is VIOLATED  # 0x1000 never answered


def test_calls_gap_unanswered_and_late():
    o = Calls(spec(ObserverType.PERIODIC_CALL, max_gap_ms=300, answer_within_ms=100, client="BE"))
    o.reset(0.0)
    o.request(0.1, 1)
    o.response(0.12, 1)
    assert o.tick(0.13).state is OK
    o.request(0.2, 2)
    change = o.tick(0.35)
    assert change.state is VIOLATED and o.detail == "call unanswered after 150 ms"
    o.response(0.36, 2)
    o.tick(0.37)
    assert o.detail == "call answered after 160 ms (max 100 ms)"
    o.request(0.4, 3)
    o.response(0.41, 3)
    assert o.tick(0.42).state is OK
    assert o.tick(0.8).state is VIOLATED and o.detail == "no call for 400 ms (max 300 ms)"


def test_a_lost_call_does_not_hold_the_observer_violated():
    o = Calls(spec(ObserverType.PERIODIC_CALL, max_gap_ms=300, answer_within_ms=100, client="BE"))
    o.reset(0.0)
    o.request(0.10, "lost")  # its response never comes (dropped in a reconnect)
    o.request(0.15, 2)
    o.response(0.16, 2)
    assert o.tick(0.4).state is OK and not o.pending
    # but a server that answers nothing keeps it violated
    o.request(0.5, 3)
    assert o.tick(0.7).state is VIOLATED


def heartbeat(mandatory=True, states=("operational",)):
    return Heartbeat(Observer("hb", ObserverType.HEARTBEAT, connection="drive.heartbeat",
                              params=MappingProxyType({"consumer_ms": 300, "states": states,
                                                       "mandatory": mandatory})))


def test_heartbeat_mandatory_and_not():
    o = heartbeat(mandatory=False)
    o.reset(0.0)
    assert o.tick(5.0) is None and o.state is UNKNOWN  # monitoring starts at the first heartbeat
    m = heartbeat(mandatory=True)
    m.reset(0.0)
    assert m.tick(0.5).state is VIOLATED and m.detail == "no heartbeat within 300 ms"


def test_heartbeat_loss_state_and_unexpected_bootup():
    o = heartbeat()
    o.reset(0.0)
    o.feed(0.0, b"\x00")  # boot-up at power on: expected
    o.feed(0.1, b"\x7f")
    assert o.tick(0.1).state is VIOLATED and o.detail == "NMT state pre_operational, expected operational"
    o.feed(0.2, b"\x05")
    assert o.tick(0.2).state is OK
    assert o.take_notices() == []
    o.feed(0.3, b"\x00")  # a reset nobody asked for
    notices = o.take_notices()
    assert len(notices) == 1 and notices[0].what.startswith("unexpected boot-up")
    assert o.tick(0.3).state is VIOLATED
    o.expect_bootup(until=1.0)
    o.feed(0.5, b"\x00")
    assert o.take_notices() == [] and o.unexpected_bootups == 1
    o.feed(0.6, b"\x05")
    assert o.tick(0.6).state is OK
    change = o.tick(1.0)
    assert change.state is VIOLATED and change.at == pytest.approx(0.9)
    assert o.detail.startswith("heartbeat lost")


def test_the_agents_own_reset_of_a_node_stays_expected_through_the_observers_reset():
    """The repair resets the node (boot-up announced until 2.0) and ends at
    1.5, re-arming the observer; its frames of the repair come in a batch
    read after that: a heartbeat from before the NMT reset, then the
    boot-up. That boot-up is the agent's own, not a brown-out."""
    o = heartbeat()
    o.reset(0.0)
    o.feed(1.0, b"\x05")
    assert o.tick(1.0).state is OK
    o.expect_bootup(until=2.0)
    o.reset(1.5)  # the repair's end
    o.feed(1.2, b"\x7f")  # (arrived before the reset, routed after it)
    o.feed(1.3, b"\x00")
    o.feed(1.6, b"\x05")
    assert o.take_notices() == [] and o.unexpected_bootups == 0
    assert o.tick(1.6).state is OK
    o.feed(1.7, b"\x00")  # after the repair's end: a reset nobody asked for, in the window or not
    assert o.unexpected_bootups == 1 and o.tick(1.7).state is VIOLATED


def test_a_node_that_resets_itself_and_comes_straight_back_stays_violated_until_reset():
    o = heartbeat()
    o.reset(0.0)
    o.feed(0.0, b"\x05")
    assert o.tick(0.0).state is OK
    o.feed(0.20, b"\x00")  # a brown-out: boot-up...
    o.feed(0.21, b"\x05")  # ...and operational again at once
    change = o.tick(0.3)
    assert change.state is VIOLATED and change.at == pytest.approx(0.20)
    assert o.detail == "unexpected boot-up: the node reset without being asked (its configuration is lost)"
    o.feed(0.4, b"\x05")
    assert o.tick(5.0) is None and o.state is VIOLATED  # heartbeats flow: still its fault
    o.reset(6.0)  # after the repair (its SDO list applied again)
    o.feed(6.1, b"\x05")
    assert o.tick(6.1).state is OK and o.reset_at is None


def test_heartbeat_malformed_frames_are_counted_and_skipped():
    o = heartbeat()
    o.reset(0.0)
    o.feed(0.1, b"")
    o.feed(0.1, b"\x33")
    assert o.malformed == 2 and o.last is None


def test_emcy_decoded_until_error_reset():
    o = Emcy(Observer("e", ObserverType.EMCY, component="drive"))
    o.reset(0.0)
    assert o.tick(0.0).state is OK
    o.feed(1.0, bytes([0x10, 0x42, 0x09, 1, 2, 3, 0, 0]))
    assert o.tick(1.0).state is VIOLATED
    assert o.detail == "EMCY 0x4210 (device temperature), error register 0x09, manufacturer 0102030000"
    o.feed(2.0, bytes(8))
    assert o.tick(2.0).state is OK
    o.feed(3.0, bytes([0x30, 0x81, 0x11]))  # 3 bytes: counted malformed, still decoded
    assert o.malformed == 1 and o.tick(3.0).state is VIOLATED
    assert "life guard or heartbeat error" in o.detail
    assert decode_emcy(b"\x01") is None


def test_error_frames_decoded_by_class():
    err = decode_error_frame(0x20000004 | 0x40, bytes([0, 0x20, 0, 0, 0, 0, 0, 0]))
    assert err.classes == ("controller", "bus_off") and err.passive and err.bus_off
    ack = decode_error_frame(0x020, bytes(8))
    assert ack.classes == ("no_ack",) and not ack.passive


def bus_state(**params):
    return BusState(Observer("b", ObserverType.BUS_STATE, component="can0",
                             params=MappingProxyType({"max_error_rate": 5, **params})))


def test_bus_state_rate_passive_busoff_silence():
    o = bus_state(silent_ms=200)
    o.reset(0.0)
    assert o.tick(0.1) is None and o.state is UNKNOWN
    o.frame(0.1)
    assert o.tick(0.15).state is OK
    for i in range(10):  # an error frame storm
        o.error_frame(0.2 + i * 0.01, decode_error_frame(0x020, bytes(8)))
    o.frame(0.3)
    assert o.tick(0.3).state is VIOLATED and o.detail == "10 error frames/s (max 5)"
    o.frame(1.4)
    assert o.tick(1.4).state is OK  # the window moved on
    o.error_frame(1.5, decode_error_frame(0x004, bytes([0, 0x10, 0, 0, 0, 0, 0, 0])))
    o.frame(1.5)
    assert o.tick(1.5).state is VIOLATED and o.detail == "error-passive"
    o.frame(2.6)
    assert o.tick(2.6).state is OK
    o.error_frame(2.7, decode_error_frame(0x040, bytes(8)))
    assert o.tick(2.7).state is VIOLATED and o.detail == "bus-off"
    o.frame(2.8)  # frames again: recovered
    assert o.tick(2.8).state is OK
    assert o.tick(3.1).state is VIOLATED and o.detail == "bus silent for 300 ms"
    o.interface_down(3.2, True)
    o.tick(3.2)
    assert o.detail == "interface down"
    assert o.by_class == {"no_ack": 10, "controller": 1, "bus_off": 1}


def proc(otype, **params):
    return Observer("p", otype, component="Motion", params=MappingProxyType(params))


def test_alive_threads_memory():
    alive, threads = Alive(proc(ObserverType.ALIVE)), Threads(proc(ObserverType.THREADS, min=6))
    memory = Memory(proc(ObserverType.MEMORY, max_mb=50))
    for o in (alive, threads, memory):
        o.reset(0.0)
        assert o.tick(0.0) is None and o.state is UNKNOWN
        o.feed(0.1, ProcessSample(pid=10, alive=True, threads=6, cpu_s=1.0, rss_mb=40))
        assert o.tick(0.1).state is OK
        o.feed(0.2, ProcessSample(pid=10, alive=True, threads=4, cpu_s=1.0, rss_mb=60))
    assert alive.tick(0.2) is None
    assert threads.tick(0.2).state is VIOLATED and threads.detail == "4 threads, expected at least 6"
    assert memory.tick(0.2).state is VIOLATED
    alive.feed(0.3, ProcessSample(pid=10, alive=True, zombie=True))
    assert alive.tick(0.3).state is VIOLATED and alive.detail == "zombie"
    alive.feed(0.4, None)
    assert alive.tick(0.4) is None and alive.detail == "no process"


def test_progress_detects_a_deadlock_and_restarts_afresh():
    o = Progress(proc(ObserverType.PROGRESS, within_ms=500))
    o.reset(0.0)
    o.feed(0.1, ProcessSample(pid=10, alive=True, threads=6, cpu_s=1.0))
    o.feed(0.2, ProcessSample(pid=10, alive=True, threads=6, cpu_s=1.1))
    assert o.tick(0.2).state is OK
    for t in (0.3, 0.5, 0.7):  # CPU time stands still: deadlocked
        o.feed(t, ProcessSample(pid=10, alive=True, threads=6, cpu_s=1.1))
    assert o.tick(0.7) is None
    change = o.tick(0.8)
    assert change.state is VIOLATED and change.at == pytest.approx(0.7)
    o.feed(0.9, ProcessSample(pid=11, alive=True, threads=6, cpu_s=0.01))  # restarted
    assert o.tick(0.9).state is OK


ROUTED = """\
buses: {can0: {interface: virtual, channel: c}, can1: {interface: virtual, channel: d}}
nodes:
  drive: {node_id: 2, bus: can0, heartbeat_ms: 100}
services: {CAN: {run: [can]}}
connections:
  SYNC: {type: frame, from: CAN, to: [drive], bus: can0, cob_id: 0x080, inputs: []}
  tpdo: {type: frame, from: drive, to: [CAN], cob_id: tpdo1}
  sdo_req: {type: frame, from: CAN, to: [drive], bus: can0, cob_id: drive.sdo_rx}
  sdo_resp: {type: frame, from: drive, to: [CAN], cob_id: sdo_tx}
  j1939: {type: frame, from: CAN, bus: can0, cob_id: 0x18FEF100, mask: 0x00FFFF00, extended: true}
observers:
  sync: {type: periodic_frame, frame: SYNC, max_gap_ms: 50}
  tpdo: {type: conditional_frame, frame: tpdo, after: SYNC, within_ms: 10}
  sdo: {type: conditional_frame, frame: sdo_resp, after: sdo_req, within_ms: 50, pair: sdo}
  hb: {type: heartbeat, node: drive}
  emcy: {type: emcy, node: drive}
  ext: {type: periodic_frame, frame: j1939, max_gap_ms: 100}
  bus: {type: bus_state, bus: can0}
"""


def msg(can_id, data=b"", **kw):
    return can.Message(arbitration_id=can_id, data=data, is_extended_id=kw.pop("ext", False), **kw)


def test_router_feeds_each_observer_and_survives_malformed_frames():
    model = parse_model(textwrap.dedent(ROUTED))
    mon = Monitor(model)
    router = FrameRouter(model, "can0", mon.logics)
    mon.reset(0.0)
    frames = [
        msg(0x080), msg(0x182, b"\x01\x02"), msg(0x702, b"\x05"),
        msg(0x602, b"\x40\x17\x10\x00\x00\x00\x00\x00"), msg(0x582, b"\x4b\x17\x10\x00\x64\x00\x00\x00"),
        msg(0x10FEF1AB, b"\x01", ext=True),  # matches the mask
        msg(0x702, b""),  # heartbeat with no data
        msg(0x082, b"\x00\x10\x01"),  # 3-byte EMCY
        msg(0x702, is_remote_frame=True),  # an RTR (node guarding request)
        msg(0x123, b"\x01"),  # nobody watches it
        msg(0x080, is_fd=True, data=bytes(12)),
        msg(0x20000020, bytes(8), is_error_frame=True, ext=True),
    ]
    for i, frame in enumerate(frames):
        router.route(0.001 * i, frame)
    mon.tick(0.02)
    states = mon.states()
    assert states["sync"] is OK and states["tpdo"] is OK and states["sdo"] is OK
    assert states["hb"] is OK and states["ext"] is OK and states["emcy"] is VIOLATED
    assert mon.logics["hb"].malformed == 1 and mon.logics["emcy"].malformed == 1
    stats = router.stats
    assert (stats.frames, stats.error_frames, stats.remote_frames, stats.fd_frames) == (11, 1, 1, 1)
    assert stats.unwatched == 1
    assert mon.logics["bus"].by_class == {"no_ack": 1}


def test_bus_load_estimate():
    # an 8-byte standard frame: 47 + 64 bits + half of 24 worst-case stuff bits
    assert FrameStats.bits_of(8, False) == 47 + 64 + 12
    stats = FrameStats()
    stats.bits = 250_000
    assert stats.load_percent(500_000, 1.0) == 50.0


def test_monitor_settles_only_after_no_change():
    model = parse_model(textwrap.dedent(ROUTED))
    mon = Monitor(model, settle_s=0.5)
    mon.reset(0.0)
    assert not mon.stable(0.4)
    mon.tick(0.3)  # mandatory-less heartbeat etc. stay unknown; periodic ones go violated
    assert mon.violated() == ["ext", "sync"]
    assert not mon.stable(0.6) and mon.stable(0.8)


def test_every_observer_type_has_its_logic():
    from candiag.observers import _LOGIC

    assert set(_LOGIC) == set(ObserverType)


def test_bus_load_over_its_bound_is_a_bus_state_violation():
    # a flood of ids nobody models: 4,500 eight-byte frames/s of 123 bits on
    # a 500 kbit/s bus is 110.7 %; the default bound is 90 % over 1 s
    model = parse_model(textwrap.dedent(ROUTED))
    mon = Monitor(model)
    router = FrameRouter(model, "can0", mon.logics)
    bus = mon.logics["bus"]
    mon.reset(0.0)

    def frames(t0, t1, per_s):
        n = round((t1 - t0) * per_s)
        for i in range(n):
            router.route(t0 + i / per_s, msg(0x123, bytes(8)))

    t = 0.0
    for step in range(20):  # 2 s at 1,000 frames/s: 24.6 %
        frames(t, t + 0.1, 1000)
        t = round(t + 0.1, 6)
        mon.tick(t)
    assert bus.state is OK and bus.load(t) == pytest.approx(24.6, abs=0.5)
    changes = []
    for step in range(15):  # the flood
        frames(t, t + 0.1, 4500)
        t = round(t + 0.1, 6)
        changes += [c for c in mon.tick(t) if c.observer == "bus"]
    (change,) = changes
    assert change.state is VIOLATED and 2.5 < change.at < 3.0  # once the window is over 90 %
    assert bus.detail == "bus load 111 % over 1000 ms (max 90 %)"
    for step in range(15):  # back to a quiet bus
        frames(t, t + 0.1, 100)
        t = round(t + 0.1, 6)
        mon.tick(t)
    assert bus.state is OK


def test_bus_load_bound_from_the_model():
    model = parse_model(textwrap.dedent(ROUTED).replace(
        "bus: {type: bus_state, bus: can0}",
        "bus: {type: bus_state, bus: can0, max_load_percent: 20, load_window_ms: 500}"))
    mon = Monitor(model)
    router = FrameRouter(model, "can0", mon.logics)
    mon.reset(0.0)
    for i in range(600):  # 1,000 frames/s for 0.6 s: 24.6 %
        router.route(i / 1000, msg(0x123, bytes(8)))
    mon.tick(0.6)
    assert mon.logics["bus"].state is VIOLATED
    assert mon.logics["bus"].detail == "bus load 25 % over 500 ms (max 20 %)"
