"""The agent at the edge: sources feed the observers, the core decides, the
executors change the world (``candiag run MODEL``).

Threads: one reader per bus (FrameSource), one per broker (the MQTT tap),
the control socket; the main loop samples processes, ticks the core and
executes its decisions. One lock guards the observers.
"""

from __future__ import annotations

import logging
import signal
import threading
import time
from pathlib import Path
from typing import Any, Callable, Mapping

from ..bus.linkstate import link_state
from ..bus.source import FrameSource
from ..errors import AdapterError, CandiagError
from ..model.types import Kind, Model, ObserverType
from ..monitor import STALL_S, Monitor, Stall
from ..observers import Heartbeat
from ..observers.frames import routers_for
from ..paths import check_path
from ..report import build_report
from ..waker import Waker, next_beat
from .control import ControlServer
from .core import AgentCore, Decision, Phase
from .eventlog import EventLog, repair_history
from .safestate import SafeState
from .sdnotify import SdNotify
from .wiring import ObserverSink, fed_by, feed_samples, process_observers

logger = logging.getLogger(__name__)


#: how long the kernel's view of a socketcan interface is reused in reports
LINK_STATE_S = 1.0
#: the frame readers' sleep between batches at most (less on a busy bus):
#: a wake-up of a reader costs some 300 us of CPU on this project's VMs,
#: most of it its code run cold, so every one saved counts (100 ms before:
#: 0.57-0.63 % of a core for the demo's 190 frames/s, 0.40-0.43 % at 200 ms);
#: monitor.MAX_LAG_S leaves a batch 100 ms to come late
FRAME_COALESCE_S = 0.2
#: where the threads wake on their beat (waker.next_beat): the frame
#: readers first, one after another, then the taps, then the loop, which
#: then finds every reader's horizon just delivered, each this far after
#: the one before (threads woken at one instant wait for the GIL: their
#: wake-ups tripled, for no CPU saved); the demo: its bus on the beat, the
#: tap 3 ms after, the loop 6 ms after
BEAT_STEP_S = 0.003


class Agent:
    #: how long a flush waits for the readers at most
    FLUSH_WAIT_S = 0.008

    def __init__(self, model: Model, *, event_log: str | Path, socket_path: str | Path | None,
                 log_dir: str | Path, dry_run: bool = False, settle_s: float | None = None,
                 verify_s: float | None = None, tick_s: float = 0.05, idle_tick_s: float = 0.2,
                 sample_s: float = 0.2, poll_sample_s: float = 0.1,
                 frame_coalesce_s: float = FRAME_COALESCE_S, channel_coalesce_s: float | None = None,
                 channel_batch_s: float | None = None,
                 stall_s: float = STALL_S, launch: bool = False, stop_on_exit: bool = False,
                 clock: Callable[[], float] = time.monotonic,
                 on_event: Callable[[dict], None] | None = None,
                 ready_checks: Mapping[str, Callable[[], bool]] | None = None,
                 metrics: tuple[str, int] | None = None,
                 publish_health: dict | None = None) -> None:
        from ..supervisor import Supervisor

        self.model = model
        self.clock = clock
        #: the loop ticks every idle_tick_s while all is well (watching, nothing
        #: violated), every tick_s otherwise, and samples the processes every
        #: sample_s (waking for it between ticks); a transition keeps its own
        #: time either way (a sample's, a frame's), and a diagnosis comes when
        #: due, not at a tick. The end of a process wakes the loop at once
        #: (its pidfd, ProcessSource.ends_seen_at_once); where one tracked has
        #: none, the loop samples every poll_sample_s instead, to notice it
        self.tick_s, self.idle_tick_s, self.sample_s = tick_s, max(tick_s, idle_tick_s), sample_s
        self.poll_sample_s = min(sample_s, poll_sample_s)
        self._waker = Waker()  # the loop's sleep, ended by stop() and by a watched process's end
        #: the readers sleep this long between batches. Frames keep their
        #: kernel stamps, so a longer sleep costs nothing but latency (a
        #: violation is logged up to a batch later, at its own time); MQTT
        #: messages are stamped when read, up to channel_coalesce_s late
        #: (default: half the tightest event-channel time bound).
        self.frame_coalesce_s = frame_coalesce_s
        self.channel_coalesce_s = channel_coalesce(model) if channel_coalesce_s is None \
            else channel_coalesce_s
        #: the tap reads and feeds what came every channel_batch_s, as the
        #: frame readers do, each message stamped by its segment's arrival
        #: (the kernel's), or by the first look, every channel_coalesce_s,
        #: that finds it there where the kernel's cannot be had
        self.channel_batch_s = max(frame_coalesce_s, self.channel_coalesce_s) \
            if channel_batch_s is None else channel_batch_s
        #: the loop (or a reader) not looking for longer than this is a stall
        #: (see AgentCore.stalled): what it missed is unknown, not evidence
        self.stall_s = stall_s
        self.launch, self.stop_on_exit, self.dry_run = launch, stop_on_exit, dry_run
        self.lock = threading.Lock()
        check_path(log_dir, "log directory", directory=True)  # root appends to what is in it
        self.log = EventLog(event_log)
        self.on_event = on_event
        self.ready_checks = dict(ready_checks or {})
        self.monitor = Monitor(model, settle_s)
        self.monitor.stall_s = stall_s
        self.logics = self.monitor.logics
        history = repair_history(event_log, time.time(), clock())
        self.core = AgentCore(model, self.monitor, self.emit, verify_s=verify_s, dry_run=dry_run,
                              history=history)
        self.routers = routers_for(model, self.logics)
        self.sources = {bus: FrameSource(model, bus, router, self.lock, clock, on_report=self.emit,
                                         coalesce_s=frame_coalesce_s, beat_phase_s=i * BEAT_STEP_S)
                        for i, (bus, router) in enumerate(self.routers.items())}
        self.sinks: dict[str, ObserverSink] = {}
        self.taps: dict[str, Any] = {}
        self.by_service = process_observers(model, self.logics)
        self.supervisor = Supervisor(model, log_dir, executors={
            "reinit": self._reinit, "stop": self._stop_other, "start": self._start_other})
        self.processes = self._process_source()
        self.safe_state = SafeState(self.emit, log_dir)
        self.samples: dict = {}
        self.cpu_percent: dict[str, float] = {}
        self._last_cpu: dict[str, tuple[float, float, int]] = {}
        self.control = ControlServer(socket_path, self._handle) if socket_path else None
        self.metrics = None
        if metrics is not None:
            from .metrics import MetricsServer

            self.metrics = MetricsServer(*metrics, self.report)
        #: publish_health: {"topic", "format", "period_s"} (HealthPublisher)
        self.health = self._health_publisher(publish_health) if publish_health else None
        self.notify = SdNotify()
        self.started = clock()
        self._stop = threading.Event()
        self._node_repairers: dict[str, Any] = {}
        self._repair_buses: list[Any] = []
        #: how late the loop woke last time, past the wait it asked for (s)
        self.loop_lag_s = 0.0
        self._link_states: dict[str, tuple[float, dict | None]] = {}  # channel -> (read at, state)

    @property
    def loop_phase_s(self) -> float:
        """Where on the beat the loop wakes: after every reader's (the
        buses', then the taps', BEAT_STEP_S apart)."""
        return (len(self.sources) + len(self.taps)) * BEAT_STEP_S

    # -- events ----------------------------------------------------------------
    def emit(self, verb: str, fields: dict) -> None:
        record = self.log.append(verb, fields)
        text = " ".join(f"{k}={_short(v)}" for k, v in fields.items())
        logger.info("%s: %s", verb, text)
        if self.health is not None:
            self.health.poke()
        if self.on_event is not None:
            try:
                self.on_event(record)
            except Exception:  # noqa: BLE001 - a listener must not stop the agent
                logger.exception("event listener failed")

    # -- set-up ------------------------------------------------------------------
    def _health_publisher(self, options: dict) -> Any:
        from ..sources.channel import watched_topics
        from .healthpub import HealthPublisher

        brokers = [cid for cid, c in self.model.components.items() if c.kind is Kind.BROKER]
        if not brokers:
            raise CandiagError("--publish-health needs a broker in the model: it publishes there")
        broker = self.model.components[brokers[0]]
        events, calls = watched_topics(self.model, broker.id)
        topic = options["topic"]
        if topic in events or any(topic == c or topic.startswith(c + "/") for c in calls):
            raise CandiagError(f"the health topic {options['topic']!r} is one the model watches")
        return HealthPublisher(broker.params["host"], broker.params["port"], options["topic"],
                               self.report, model=self.model.name,
                               fmt=options.get("format", "report"),
                               period_s=options.get("period_s", 10.0))

    def _process_source(self) -> Any:
        from ..sources.processes import ProcessSource

        return ProcessSource(self.model, self.supervisor.pid, waker=self._waker)

    def _start_taps(self) -> None:
        from ..sources.channel import watched_topics
        from ..sources.mqtt import MqttTap

        for cid, comp in self.model.components.items():
            if comp.kind is not Kind.BROKER:
                continue
            events, calls = watched_topics(self.model, cid)
            if not events and not calls:
                continue
            sink = ObserverSink(self.model, self.logics, self.lock, cid, on_report=self.emit,
                                monitor=self.monitor)
            tap = MqttTap(comp.params["host"], comp.params["port"], events, calls, sink,
                          clock=self.clock, reconnect_min_s=0.05, reconnect_max_s=0.5, keepalive_s=2,
                          coalesce_s=self.channel_coalesce_s, batch_s=self.channel_batch_s,
                          beat_phase_s=(len(self.sources) + len(self.taps)) * BEAT_STEP_S)
            self.sinks[cid], self.taps[cid] = sink, tap
            tap.start()
        self.monitor.set_horizons(
            [(_horizon(source), fed_by(self.model, bus))
             for bus, source in self.sources.items()]
            + [(_horizon(tap), fed_by(self.model, cid)) for cid, tap in self.taps.items()],
            names=[*self.sources, *self.taps])

    def start(self) -> None:
        if self.control is not None:
            self.control.start()
        if self.metrics is not None:
            try:
                self.metrics.start()
            except CandiagError:
                if self.control is not None:
                    self.control.stop()
                raise
            self.emit("metrics", {"listen": f"{self.metrics.host}:{self.metrics.port}"})
        if self.launch:
            for cid, comp in self.model.components.items():
                if comp.kind in (Kind.BROKER, Kind.SERVICE) and comp.restartable and \
                        comp.params.get("run") and not self.supervisor.is_running(cid):
                    try:
                        self.supervisor.start(cid, ready=self.ready_checks.get(cid))
                        self.emit("launched", {"component": cid, "pid": self.supervisor.pid(cid)})
                    except CandiagError as exc:
                        self.emit("launch failed", {"component": cid, "error": str(exc)})
        for source in self.sources.values():
            source.start()
        self._start_taps()
        if self.health is not None:
            self.health.start()
        with self.lock:
            self.core.start(self.clock())
        give_back_memory()
        self.notify.ready("watching")

    def stop(self) -> None:
        self._stop.set()
        self._waker.wake()

    def close(self) -> None:
        self.notify.stopping()
        if self.health is not None:
            self.health.stop()
        for tap in self.taps.values():
            tap.stop()
        for source in self.sources.values():
            source.stop()
        for repairer in self._node_repairers.values():
            repairer.close()
        for can_bus in self._repair_buses:
            try:
                can_bus.shutdown()
            except Exception:  # noqa: BLE001 - closing down
                logger.debug("repair bus shutdown failed", exc_info=True)
        if self.stop_on_exit:
            self.supervisor.stop_all()
        else:  # what the model says: services with on_agent_exit: stop
            for cid, comp in self.model.components.items():
                if comp.params.get("on_agent_exit") == "stop" and comp.restartable:
                    try:
                        self.supervisor.stop(cid)
                    except CandiagError as exc:
                        logger.warning("stop on exit failed: service=%s error=%s", cid, exc)
        if self.control is not None:
            self.control.stop()
        if self.metrics is not None:
            self.metrics.stop()
        running = self.safe_state.join(SAFE_STATE_EXIT_WAIT_S)
        if running:
            logger.warning("safe state still running at exit: components=%s", ",".join(running))
        self.emit("stopped", {})
        self.log.close()

    # -- the loop ------------------------------------------------------------------
    def run(self, duration_s: float | None = None) -> None:
        """Run until stop() (or SIGINT/SIGTERM when called from the main thread)."""
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, lambda *_: self.stop())
        self.start()
        end = None if duration_s is None else self.clock() + duration_s
        next_sample = 0.0
        next_tick = 0.0
        next_watchdog = 0.0
        looked = None  # when the loop last looked, plus the wait it planned then
        beat = self.clock is time.monotonic  # the readers' beat is of that clock
        try:
            while not self._stop.is_set():
                now = self.clock()
                if end is not None and now >= end:
                    break
                self._check_stall(looked, now)
                ended = self._waker.watched_ready  # a process ended: sampled and judged now
                if now >= next_sample - 0.002 or ended:  # (a tick as long as the period: every tick)
                    self._waker.watched_ready = False
                    self._sample(now)
                    period = self.sample_s if self.processes.ends_seen_at_once \
                        else self.poll_sample_s
                    next_sample = next_beat(period, self.loop_phase_s, now) if beat else now + period
                if self.monitor.violated() and self.monitor.settled_by_clock(now) \
                        and not self.monitor.delivered(now):
                    flushed = self._flush(now)
                    self._check_stall(now + self.FLUSH_WAIT_S, flushed)
                    now = flushed
                # while all is well the core ticks every idle_tick_s, and a
                # wake-up for a sample alone only samples (what it shows is
                # judged at the next tick, at the sample's time)
                if now >= next_tick - 0.002 or ended or self.monitor.violated() \
                        or self.core.phase is not Phase.WATCHING:
                    next_tick = next_beat(self.idle_tick_s, self.loop_phase_s, now) if beat \
                        else now + self.idle_tick_s
                    with self.lock:
                        decision = self.core.tick(now)
                    if decision is not None:
                        self._execute(decision)
                        now = self.clock()  # a repair takes its time: no stall
                for source in self.sources.values():
                    source.check()
                if self.log.pending:  # a full disk: write what waits once it takes it
                    self.log.retry()
                if self.notify.watchdog_s and now >= next_watchdog:
                    self.notify.watchdog()
                    next_watchdog = now + self.notify.watchdog_s / 2
                # wake at the tick, at the next process sample (its period
                # holds whatever woke the loop in between), or exactly when the
                # settle time runs out with something violated (a diagnosis is
                # due then, not up to a tick later)
                violated = self.monitor.violated()
                wait = self.tick_s if violated or self.core.phase is not Phase.WATCHING \
                    else self.idle_tick_s
                clock = self.clock()
                wait = min(wait, max(0.0, next_sample - clock))
                if end is not None:  # candiag check: report when the duration is up
                    wait = min(wait, max(0.0, end - clock))
                if violated:
                    due = self.monitor.last_change + self.monitor.settle_s - clock
                    if 0 < due < wait:
                        wait = due + 0.0005  # a wait may end a hair early: not before it is due
                    elif due <= 0 and not self.monitor.stable(clock):
                        wait = 0.001  # due, but a reader has not delivered up to now: soon again
                looked = now + wait  # (from the tick: a stall after it counts too)
                self._waker.sleep(wait)
                if not self._stop.is_set():
                    self.loop_lag_s = max(0.0, self.clock() - clock - wait)
        finally:
            self.close()

    def _check_stall(self, expected: float | None, now: float) -> None:
        """The loop meant to look again by ``expected`` and looks only at
        ``now``: beyond ``stall_s`` the agent stalled (stopped, starved,
        paused), and the time between is unknown."""
        if expected is not None and now - expected > self.stall_s:
            with self.lock:
                self.core.stalled(Stall("agent", expected, now))
            for source in self.sources.values():
                source.skip_before(now)

    def _flush(self, now: float) -> float:
        """A diagnosis is due but a reader sleeps between batches: wake the
        readers and give them a few ms to deliver up to now."""
        for reader in [*self.sources.values(), *self.taps.values()]:
            reader.flush()
        until = now + self.FLUSH_WAIT_S
        while not self.monitor.delivered(now) and now < until:
            time.sleep(0.0005)
            now = self.clock()
        return now

    def _sample(self, now: float) -> None:
        try:
            samples = self.processes.sample(now)
        except Exception as exc:  # noqa: BLE001 - a robot that misbehaves must not kill us
            logger.warning("sampling failed: error=%s", exc)
            return
        for cid, sample in samples.items():
            if sample is None or sample is self.samples.get(cid):  # not read again this time
                continue
            prev = self._last_cpu.get(cid)
            if prev is not None and prev[2] == sample.pid and now > prev[0]:
                self.cpu_percent[cid] = 100.0 * (sample.cpu_s - prev[1]) / (now - prev[0])
            self._last_cpu[cid] = (now, sample.cpu_s, sample.pid)
        self.samples = samples
        with self.lock:
            feed_samples(self.by_service, now, samples)

    # -- executing decisions -------------------------------------------------------
    def _execute(self, decision: Decision) -> None:
        for comp, argv in decision.safe_state:
            self._safe_state(comp, argv, decision.dry_run)
        if decision.plan is None or decision.dry_run:
            return
        plan = decision.plan
        t0 = self.clock()
        try:
            result = self.supervisor.execute(plan, ready=self.ready_checks.get)
        except Exception as exc:  # noqa: BLE001 - report, never die
            logger.exception("repair crashed")
            with self.lock:
                self.core.repair_done(self.clock(), False, {"error": str(exc)})
            return
        for step in result.steps:
            self.emit("step", {"action": getattr(step.action, "value", step.action),
                               "component": step.component, "ok": step.ok,
                               "duration_ms": round(step.duration_s * 1e3, 1),
                               "error": step.error, "skipped": step.skipped,
                               "recovery": step.recovery})
        with self.lock:
            self.core.repair_done(self.clock(), result.ok,
                                  {"not_started": list(result.not_started),
                                   "took_ms": round((self.clock() - t0) * 1e3, 1)})

    def _safe_state(self, comp: str, argv: tuple[str, ...], dry_run: bool) -> None:
        if dry_run:
            self.emit("safe state", {"component": comp, "argv": list(argv), "dry_run": True})
            return
        self.safe_state.run(comp, argv)  # in a thread of its own: the loop goes on watching

    def _node_repairer(self, bus: str) -> Any:
        repairer = self._node_repairers.get(bus)
        if repairer is None:
            from ..bus.nodes import NodeRepairer
            from ..bus.source import open_bus

            can_bus = open_bus(self.model.components[bus])  # its own: two readers split frames
            self._repair_buses.append(can_bus)
            repairer = NodeRepairer(self.model, bus, can_bus, expect_bootup=self._expect_bootup)
            self._node_repairers[bus] = repairer
        return repairer

    def _expect_bootup(self, node: str, until: float) -> None:
        with self.lock:
            for oid, spec in self.model.observers.items():
                logic = self.logics.get(oid)
                if isinstance(logic, Heartbeat) and spec.connection == f"{node}.heartbeat":
                    logic.expect_bootup(until)

    def _reinit(self, step: Any) -> Any:
        comp = self.model.components[step.component]
        report = self._node_repairer(comp.params["bus"]).reinit(comp)
        self.emit("node reinit", {"node": comp.id, "ok": report.ok, **_report_fields(report)})
        if not report.ok:
            raise AdapterError(f"node {comp.id} did not come back: {report.describe()}")
        return report

    def _stop_other(self, step: Any) -> None:
        return None  # a bus is restarted as one step, at its start

    def _start_other(self, step: Any) -> Any:
        comp = self.model.components[step.component]
        if comp.kind is not Kind.BUS:
            raise AdapterError(f"no executor for start of {comp.kind.value} {comp.id}")
        from ..bus.restart import restart_bus

        report = restart_bus(comp, self.sources.get(comp.id))
        self.emit("bus restart", {"bus": comp.id, "ok": report.ok, **_report_fields(report)})
        if not report.ok:
            raise AdapterError(f"bus {comp.id} restart failed")
        return report

    # -- the health report -----------------------------------------------------------
    def report(self) -> dict:
        now = self.clock()
        with self.lock:
            agent = self.core.status()
            if agent.get("last_diagnosis") and agent["last_diagnosis"].get("at") is not None:
                agent["last_diagnosis"]["ago_s"] = round(now - agent["last_diagnosis"]["at"], 3)
            agent["dry_run"] = self.dry_run
            agent["events"] = self.log.count
            agent["event_log"] = self.log.status()
            agent["safe_state"] = self.safe_state.status()
            agent["loop_lag_s"] = round(self.loop_lag_s, 6)
            report = build_report(self.model, self.logics, now, routers=self.routers,
                                samples=self.samples, cpu_percent=self.cpu_percent,
                                started=self.started, agent=agent,
                                channel={cid: {"connected": s.connected, "malformed": s.malformed}
                                         for cid, s in self.sinks.items()})
        # during a repair and its verification the robot is not healthy yet,
        # even where the reset observers have nothing to say so far
        report["healthy"] = report["healthy"] and agent["phase"] == "watching"
        for bus in report["buses"]:  # the controller as the kernel has it (outside the lock)
            if bus["interface"] == "socketcan":
                kernel = self._link_state(str(bus["channel"]))
                if kernel is not None:
                    bus["kernel"] = kernel
        return report

    def _link_state(self, channel: str) -> dict | None:
        """The kernel's view of a socketcan interface (an `ip` run), at most
        one run per LINK_STATE_S: status, metrics scrapes and health
        publishing each build a report, a poller many a second."""
        now = time.monotonic()
        cached = self._link_states.get(channel)
        if cached is None or now - cached[0] >= LINK_STATE_S:
            cached = self._link_states[channel] = (now, link_state(channel))
        return cached[1]

    def _handle(self, request: dict) -> dict:
        cmd = request.get("cmd")
        if cmd == "ping":
            return {"pong": True}
        if cmd == "status":
            return self.report()
        return {"error": f"unknown command {cmd!r}; known: ping, status"}


#: how long the agent, exiting, waits for safe-state commands still running
SAFE_STATE_EXIT_WAIT_S = 5.0

#: the MQTT tap's batches are this far apart at most
MAX_CHANNEL_COALESCE_S = 0.05


def channel_coalesce(model: Model) -> float:
    """How long the event-channel tap may let messages gather: half the
    tightest time bound of the observers it feeds (an answer within, a
    response within, a largest gap), at most 50 ms. A message is stamped
    when it is read, up to that late, so a latency or gap it measures comes
    out rounded up to the next batch, less than that much over: an answer
    in half its bound is never taken for late, and with batches at a
    fraction of the bound (the robot: answers within 100 ms, batches 50 ms
    apart) one within the bound is taken for late only by the jitter of a
    wake-up."""
    bounds = []
    for spec in model.observers.values():
        p = spec.params
        if spec.type in (ObserverType.PERIODIC_EVENT, ObserverType.PERIODIC_CALL,
                         ObserverType.CONDITIONAL_EVENT):
            bounds += [float(p[k]) for k in ("max_gap_ms", "answer_within_ms", "within_ms")
                       if p.get(k)]
    if not bounds:
        return MAX_CHANNEL_COALESCE_S
    return min(MAX_CHANNEL_COALESCE_S, min(bounds) / 2 / 1e3)


def give_back_memory() -> bool:
    """Once started: collect what loading the model and starting up left
    (parsed YAML, device files, imports' temporaries) and hand the C
    heap's free pages back to the system (glibc's ``malloc_trim``): some
    1.6 MB of the demo agent's resident memory, which would otherwise stay
    counted for as long as the agent runs. Whether it trimmed; elsewhere
    (another libc, no ctypes) nothing is done."""
    import gc

    gc.collect()
    try:
        import ctypes

        trim = ctypes.CDLL(None).malloc_trim
    except (ImportError, OSError, AttributeError) as exc:
        logger.debug("memory not given back: no malloc_trim here (%s)", exc)
        return False
    trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int
    return bool(trim(0))


def _horizon(source: Any) -> Callable[[], float]:
    return lambda: source.horizon


def _short(value: Any) -> str:
    if isinstance(value, (list, tuple)):
        return ",".join(map(str, value)) or "-"
    return str(value)


def _report_fields(report: Any) -> dict:
    to_json = getattr(report, "to_json", None)
    if callable(to_json):
        return {"report": to_json()}
    return {}
