"""The edges of learning: a live bus (python-can), recorded logs, the
robot's processes (psutil and their CPU clocks), the MQTT broker (a socket
of our own, as the tap has), and the names in EDS and DBC files (canopen,
cantools). Each failure becomes an :class:`~candiag.errors.AdapterError`
that says what and where."""

from __future__ import annotations

import logging
import os
import socket
import subprocess
import threading
import time
from pathlib import Path
from typing import Callable, Iterable, Sequence

from ..errors import AdapterError
from ..model import canopen_ids
from ..replay import LogError, read_log
from ..sources import mqttwire
from .broker import BrokerLearner
from .bus import BusLearner
from .records import LearnedService, Names
from .stats import GapStats

logger = logging.getLogger(__name__)

Clock = Callable[[], float]
#: how often processes are sampled while learning
SAMPLE_S = 0.1
READ_S = 0.05
#: MQTT keepalive of the learning subscriber (a PINGREQ every half of it)
KEEPALIVE_S = 60


def learn_logs(learner: BusLearner, paths: Sequence[str]) -> None:
    """Every frame of each log, each as a recording of its own."""
    for path in paths:
        learner.new_recording()
        try:
            log = read_log(path)
            for msg in log:
                learner.feed(msg)
        except LogError as exc:
            raise AdapterError(str(exc)) from exc
        if log.error:  # the reading stopped early: what came after is not known
            raise AdapterError(log.error)
        if log.skipped:  # as replay does: the rest is learned from, the skipped named
            first, unit = log.bad[0], log.unit
            learner.read_notes.append(
                f"{path}: {log.skipped} unreadable {unit}{'s' if log.skipped != 1 else ''} skipped "
                f"(the first: {unit} {first.line}: {first.reason})")


def open_bus(interface: str, channel: str, bitrate: int | None = None):  # -> can.BusABC
    import can

    kwargs = {"bitrate": bitrate} if bitrate else {}
    try:
        return can.Bus(interface=interface, channel=channel, **kwargs)
    except Exception as exc:  # noqa: BLE001 - python-can raises many kinds for a bus it cannot open
        raise AdapterError(f"cannot open bus {interface}:{channel}: {exc}") from exc


def listen(bus, learner: BusLearner | None, duration: float, *, clock: Clock = time.monotonic,
           every: Callable[[float], None] | None = None) -> None:
    """Frames of ``bus`` into ``learner`` for ``duration`` s of ``clock``;
    ``every(now)`` is called at least every :data:`SAMPLE_S` (the process
    sampler). Without a bus it only waits and calls ``every``."""
    import can

    end = clock() + duration
    next_sample = clock()
    while True:
        now = clock()
        if now >= end:
            break
        if every is not None and now >= next_sample:
            every(now)
            next_sample = now + SAMPLE_S
        wait = max(0.0, min(end, next_sample) - now)
        if bus is None:
            time.sleep(wait)
            continue
        try:
            msg = bus.recv(timeout=min(wait, READ_S))
        except can.CanError as exc:
            raise AdapterError(f"reading the bus failed: {exc}") from exc
        if msg is not None and learner is not None:
            learner.feed(msg)


# -- processes ---------------------------------------------------------------
class ProcessSampler:
    """Finds each ``--service NAME=PATTERN`` (by the supervisor's rule) and
    ``--unit UNIT`` (its MainPID) once, then samples whether it lives and
    when its CPU time advances."""

    def __init__(self, patterns: Sequence[tuple[str, str]], units: Sequence[str]) -> None:
        self.services = [LearnedService(name, "process", pattern=pattern)
                         for name, pattern in patterns]
        self.services += [LearnedService(unit_name(unit), "systemd", unit=unit) for unit in units]
        self._cpu: dict[str, tuple[float, float]] = {}  # name -> (cpu s, when it last advanced)
        self._find()

    def _find(self) -> None:
        import psutil

        from ..supervisor.os_effects import all_processes
        from ..supervisor.observe import find_process

        processes = list(all_processes()) if any(s.pattern for s in self.services) else []
        for s in self.services:
            if s.pattern is not None:
                info = find_process(processes, match=s.pattern)
                s.pid = info.pid if info is not None else None
            else:
                s.pid = _main_pid(s.unit or s.name)
            if s.pid is None:
                continue
            s.progress = GapStats()
            try:
                proc = psutil.Process(s.pid)
                if s.backend == "process":
                    s.argv, s.cwd = proc.cmdline() or None, proc.cwd()
            except psutil.Error:
                pass

    def sample(self, now: float) -> None:
        from ..sources.processes import cpu_clock_id

        for s in self.services:
            if s.pid is None:
                continue
            s.samples += 1
            try:
                cpu = time.clock_gettime(cpu_clock_id(s.pid))
            except OSError:
                continue  # gone
            s.alive_samples += 1
            last = self._cpu.get(s.name)
            if last is None:
                self._cpu[s.name] = (cpu, now)
            elif cpu > last[0]:
                s.progress.add(now - last[1])  # type: ignore[union-attr]
                s.cpu_advanced = True
                self._cpu[s.name] = (cpu, now)


def unit_name(unit: str) -> str:
    return unit[:-len(".service")] if unit.endswith(".service") else unit


def _main_pid(unit: str) -> int | None:
    try:
        out = subprocess.run(["systemctl", "show", "--property=MainPID", "--value", unit],
                             capture_output=True, text=True, timeout=10, check=False).stdout
        pid = int(out.strip() or 0)
    except (OSError, ValueError, subprocess.TimeoutExpired):
        return None
    return pid or None


# -- the broker --------------------------------------------------------------
class BrokerListener:
    """Subscribes to ``pattern`` (an MQTT filter: ``#`` for all) on the
    broker and feeds every message, with the time it was read, to a
    :class:`BrokerLearner`, in a thread of its own until :meth:`stop`."""

    def __init__(self, host: str, port: int, pattern: str, *, clock: Clock = time.monotonic) -> None:
        self.learner = BrokerLearner(host, port)
        self.clock = clock
        self.error: str | None = None
        self._decoder = mqttwire.Decoder()
        try:
            self.sock = socket.create_connection((host, port), timeout=5)
        except OSError as exc:
            raise AdapterError(f"cannot connect to broker {host}:{port}: {exc}") from exc
        try:
            self._subscribe(host, port, pattern)
        except BaseException:
            self.sock.close()
            raise
        self.sock.settimeout(READ_S)
        self._stop = threading.Event()
        self._started = clock()
        self._thread = threading.Thread(target=self._run, name="learn-broker", daemon=True)
        self._thread.start()

    def _subscribe(self, host: str, port: int, pattern: str) -> None:
        try:
            self.sock.sendall(mqttwire.connect(f"candiag-learn-{os.getpid()}", KEEPALIVE_S))
            _, code = mqttwire.decode_connack(self._expect(mqttwire.CONNACK))
            if code:
                raise AdapterError(f"broker {host}:{port} refused the connection: "
                                   f"{mqttwire.connack_reason(code)}")
            self.sock.sendall(mqttwire.subscribe(1, [pattern]))
            _, codes = mqttwire.decode_suback(self._expect(mqttwire.SUBACK))
            if mqttwire.SUBACK_FAILURE in codes:
                raise AdapterError(f"broker {host}:{port} refused the subscription to {pattern}")
        except (OSError, mqttwire.ProtocolError) as exc:
            raise AdapterError(f"cannot subscribe to {pattern} on broker {host}:{port}: {exc}") from exc

    def _expect(self, kind: int) -> bytes:
        """The body of the next packet, which must be of ``kind`` (the
        broker's answer to CONNECT or SUBSCRIBE; a PUBLISH before the SUBACK
        is kept)."""
        while True:
            data = self.sock.recv(65536)
            if not data:
                raise mqttwire.ProtocolError("the broker closed the connection")
            for got, flags, body in self._decoder.feed(data):
                if got == kind:
                    return body
                if got == mqttwire.PUBLISH:
                    self.learner.message(self.clock(), *mqttwire.decode_publish(flags, body))
                else:
                    raise mqttwire.ProtocolError(f"expected {mqttwire.PACKET_NAMES[kind]}, got "
                                                 f"{mqttwire.PACKET_NAMES.get(got, got)}")

    def _run(self) -> None:
        decoder = self._decoder
        pinged = self.clock()
        try:
            while not self._stop.is_set():
                if self.clock() - pinged >= KEEPALIVE_S / 2:  # the broker keeps us past the keepalive
                    self.sock.sendall(mqttwire.pingreq())
                    pinged = self.clock()
                try:
                    data = self.sock.recv(65536)
                except socket.timeout:
                    continue
                if not data:
                    self.error = "the broker closed the connection"
                    return
                now = self.clock()
                for kind, flags, body in decoder.feed(data):
                    if kind == mqttwire.PUBLISH:
                        topic, payload = mqttwire.decode_publish(flags, body)
                        self.learner.message(now, topic, payload)
        except (OSError, mqttwire.ProtocolError) as exc:
            self.error = str(exc)

    def stop(self):  # -> LearnedBroker
        self._stop.set()
        self._thread.join()
        try:
            self.sock.sendall(mqttwire.disconnect())
        except OSError:
            pass
        self.sock.close()
        if self.error is not None:
            raise AdapterError(f"broker {self.learner.broker.host}:{self.learner.broker.port}: "
                               f"{self.error}")
        self.learner.broker.duration_s = self.clock() - self._started
        return self.learner.broker


# -- EDS and DBC ---------------------------------------------------------------
def eds_names(specs: Iterable[tuple[int, str]], model_dir: Path | None) -> Names:
    """Each node's product name and PDO COB-IDs from its EDS (canopen's
    ``import_od``); the EDS path as the model writes it (relative to the
    model's folder where there is one)."""
    import canopen

    names = Names()
    for node_id, path in specs:
        try:
            od = canopen.import_od(path, node_id)
        except Exception as exc:  # noqa: BLE001 - canopen raises what its parsers raise
            raise AdapterError(f"--eds {node_id}={path}: cannot read the EDS: {exc}") from exc
        product = getattr(od.device_information, "product_name", None)
        if product:
            names.nodes[node_id] = str(product)
        absolute = os.path.abspath(path)
        names.eds[node_id] = os.path.relpath(absolute, model_dir) if model_dir else absolute
        for base, kind in ((0x1800, "tpdo"), (0x1400, "rpdo")):
            for n in range(4):
                cob = _pdo_cob_id(od, base + n)
                if cob is not None:
                    names.pdos[cob] = (node_id, f"{kind}{n + 1}")
    return names


def _pdo_cob_id(od, index: int) -> int | None:
    """The COB-ID of a PDO's communication parameter (sub 1), if valid."""
    try:
        var = od[index][1]
    except KeyError:
        return None
    value = var.default if var.default is not None else var.value
    if not isinstance(value, int) or value & 0x80000000:  # bit 31: PDO not valid
        return None
    cob = value & 0x7FF
    return cob if cob and cob not in (canopen_ids.NMT, canopen_ids.SYNC) else None


def dbc_names(paths: Sequence[str], names: Names) -> None:
    """Message names and senders of DBC files (cantools), into ``names``."""
    try:
        import cantools
    except ImportError:
        raise AdapterError("--dbc needs cantools (pip install cantools)") from None
    for path in paths:
        try:
            db = cantools.database.load_file(path)
        except Exception as exc:  # noqa: BLE001 - cantools raises many kinds on a bad file
            raise AdapterError(f"--dbc {path}: cannot read: {exc}") from exc
        for message in db.messages:
            sender = message.senders[0] if message.senders else None
            names.messages[(message.frame_id, bool(message.is_extended_frame))] = (message.name, sender)
