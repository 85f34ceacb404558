"""Fuzzing, seeded and bounded: mutated model files through the loader and
``diagnose``, mutated bus logs through the log reader and ``replay``. The
goal: every input ends in an exit status (0, 1 or 2), never a traceback,
never a hang, in bounded memory. Each run goes in a child process of its
own, whose peak RSS is the memory measured; the test prints its counts
(shown with -s) and stays under 30 s on a 2-core machine."""

from __future__ import annotations

import contextlib
import io
import json
import random
import re
import signal
import subprocess
import sys
from collections import Counter
from pathlib import Path
from typing import Callable, Iterator

from candiag.cli import main
from candiag.model.located import compose
from candiag.model.loader import load_model
from candiag.replay import read_log, replay

from .conftest import MODELS, ROOT

ROBOT = MODELS / "robot.yaml"
CASES = 520
#: a case that runs longer than this is a hang
HANG_S = 5.0
#: the child's peak RSS: the interpreter, candiag and python-can take about
#: 40 MB; a billion-laughs model took 680 MB before loading was bounded
PEAK_MB = 150

#: values put in place of a token: wrong types, bad numbers, YAML oddities
VALUES = [b"-1", b"0", b".nan", b".inf", b"-.inf", b"1.0e+400", b"9" * 5000, b"0x7FF", b"0x800",
          b"0x1FFFFFFF", b"''", b"null", b"[]", b"{}", b"true", b'"a\\0b"', b"2020-13-45",
          b"!!int ''", b"~", b"1:2:3", b"0o17", b"_", b"-0x80", b"1e3", b"127", b"128", b"0x080",
          b"0x000", b"0x085", b"0x702", b"tpdo1", b"drive.rpdo1", b"sonar.tpdo1", b"[a, b]"]
#: pieces inserted anywhere: syntax, aliases, tags, bytes that are not UTF-8
SNIPPETS = [b"\xb0", b"\x00", b"\xff\xfe", b"\t", b"&a ", b"*a", b"<<: *a\n", b"!!python/object:os.system ",
            b"!!binary x ", b"!!set ", b"? ", b": ", b"- ", b"{", b"}", b"[", b"]", b"'", b'"', b"#",
            b"\r", b"\n  ", b"\n", b",", b"%YAML 1.1\n", b"---\n", b"...\n", b"|\n", b">-\n",
            b"\xc3", b"\xe2\x82", b"\x1b", b"&b [*b]"]


class Hang(Exception):
    pass


@contextlib.contextmanager
def bounded(seconds: float) -> Iterator[None]:
    """Raises Hang in the case that runs past ``seconds`` (SIGALRM)."""
    def expire(signum, frame):
        raise Hang(f"no end after {seconds} s")

    previous = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def mutate(rng: random.Random, data: bytes, words: list[bytes]) -> bytes:
    """One to three random edits of ``data``."""
    for _ in range(rng.randint(1, 3)):
        data = rng.choice(_EDITS)(rng, data, words)
    return data


def _lines(rng: random.Random, data: bytes, words: list[bytes]) -> bytes:
    lines = data.split(b"\n")
    i, j = rng.randrange(len(lines)), rng.randrange(len(lines))
    op = rng.randrange(5)
    if op == 0:
        del lines[i]
    elif op == 1:
        lines.insert(i, lines[j])
    elif op == 2:
        lines[i], lines[j] = lines[j], lines[i]
    elif op == 3:
        lines[i] = b"  " + lines[i]
    else:
        lines[i] = lines[i][2:]
    return b"\n".join(lines)


_TOKEN = re.compile(rb"0x[0-9A-Fa-f]+|\d+(?:\.\d+)?|[A-Za-z_][\w.]*")


def _token(rng: random.Random, data: bytes, words: list[bytes]) -> bytes:
    tokens = list(_TOKEN.finditer(data))
    if not tokens:
        return data
    m = rng.choice(tokens)
    value = rng.choice(VALUES) if rng.random() < 0.5 else rng.choice(words)
    return data[:m.start()] + value + data[m.end():]


def _insert(rng: random.Random, data: bytes, words: list[bytes]) -> bytes:
    at = rng.randrange(len(data) + 1)
    return data[:at] + rng.choice(SNIPPETS) + data[at:]


def _truncate(rng: random.Random, data: bytes, words: list[bytes]) -> bytes:
    return data[:rng.randrange(len(data) + 1)]


def _flip(rng: random.Random, data: bytes, words: list[bytes]) -> bytes:
    if not data:
        return data
    at = rng.randrange(len(data))
    return data[:at] + bytes([rng.randrange(256)]) + data[at + 1:]


_EDITS: list[Callable[[random.Random, bytes, list[bytes]], bytes]] = [
    _lines, _lines, _token, _token, _token, _insert, _insert, _truncate, _flip]


def _run(argv: list[str]) -> tuple[int, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(argv)
    return code, err.getvalue()


def _crash(code: int, err: str) -> bool:
    return code not in (0, 1, 2) or "error: unexpected" in err or "Traceback" in err


def _case(workdir: Path, name: str, data: bytes, run: Callable[[], str],
          counts: Counter, crashes: list) -> None:
    """One case: ``run`` returns its outcome or raises; a crash or a hang
    keeps its input in ``workdir``."""
    try:
        with bounded(HANG_S):
            counts[run()] += 1
    except Exception as exc:  # noqa: BLE001 - what the fuzzer looks for
        crashes.append((name, f"{type(exc).__name__}: {exc}"[:300]))
        (workdir / f"crash-{name}").write_bytes(data)


def fuzz_models(workdir: Path) -> dict:
    """Mutations of models/robot.yaml through ``candiag diagnose`` (its
    loader, then the kernel and the planner where the model loads)."""
    rng = random.Random(12)
    base = ROBOT.read_bytes()
    words = sorted(set(re.findall(rb"[A-Za-z_][\w.]*", base)))
    observers = sorted(load_model(ROBOT).observers)
    path = workdir / "robot.yaml"
    (workdir / "eds").symlink_to(MODELS / "eds")  # the model's EDS files, relative to it
    counts: Counter = Counter()
    crashes: list = []
    for case in range(CASES):
        data = mutate(rng, base, words)
        picked = rng.sample(observers, 4)

        def run() -> str:
            path.write_bytes(data)
            code, err = _run(["diagnose", str(path), "--violated", ",".join(picked[:2]),
                              "--ok", ",".join(picked[2:]), "--json"])
            if _crash(code, err):
                raise RuntimeError(err.strip().splitlines()[-1])
            return "broken model" if "error: broken model" in err else f"exit {code}"

        _case(workdir, f"{case}.yaml", data, run, counts, crashes)
    return {"counts": counts, "crashes": crashes}


def fuzz_logs(workdir: Path) -> dict:
    """Mutations of a candump .log and a Vector .asc of the robot's bus
    through the log reader and the replay engine, every fifth through the
    ``candiag replay`` command."""
    from .test_replay import robot_bus, write_log

    rng = random.Random(11)
    robot = load_model(ROBOT)
    bases = {}
    for suffix in (".log", ".asc"):
        clean = workdir / f"clean{suffix}"
        write_log(clean, robot_bus(seconds=1.5, drive_until=1.0))
        bases[suffix] = clean.read_bytes()
    words = [b"can0", b"vcan0", b"080", b"182", b"702", b"Rx", b"Tx", b"d", b"8", b"R", b"#", b"##1",
             b"ErrorFrame", b"1000.000000", b"-1.0", b"nan", b"inf", b"0", b"1e308", b"FFFFFFFF"]
    counts: Counter = Counter()
    crashes: list = []
    for case in range(CASES):
        suffix = ".log" if case % 2 == 0 else ".asc"
        data = mutate(rng, bases[suffix], words)
        path = workdir / f"case{suffix}"

        def run() -> str:
            path.write_bytes(data)
            if case % 5 == 0:
                code, err = _run(["replay", str(ROBOT), str(path), "--json"])
                if _crash(code, err):
                    raise RuntimeError(err.strip().splitlines()[-1])
                return f"replay exit {code}"
            _, _, error = replay(robot, read_log(str(path)))
            return "log error" if error else "read"

        _case(workdir, f"{case}{suffix}", data, run, counts, crashes)
    return {"counts": counts, "crashes": crashes}


def _in_child(name: str, workdir: Path) -> dict:
    """Runs ``fuzz_<name>`` in a fresh interpreter; its result, seconds and
    peak RSS."""
    code = (f"import json, resource, sys, time; from pathlib import Path; "
            f"from tests.test_fuzz import fuzz_{name}; t = time.monotonic(); "
            f"out = fuzz_{name}(Path(sys.argv[1])); out['seconds'] = time.monotonic() - t; "
            f"out['peak_kb'] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss; "
            f"print(json.dumps(out))")
    proc = subprocess.run([sys.executable, "-c", code, str(workdir)], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _report(name: str, result: dict, workdir: Path) -> None:
    counts = result["counts"]
    print(f"\nfuzz {name}: {sum(counts.values()) + len(result['crashes'])} cases in "
          f"{result['seconds']:.1f} s, peak RSS {result['peak_kb'] / 1024:.0f} MB; "
          + ", ".join(f"{k} {v}" for k, v in sorted(counts.items()))
          + f"; tracebacks or hangs {len(result['crashes'])}")
    for case, what in result["crashes"][:10]:
        print(f"  crash: {case}: {what}")
    if result["crashes"]:
        print(f"  inputs kept in {workdir}")


def test_fuzz_model_files_through_loader_and_diagnose(tmp_path, capsys):
    result = _in_child("models", tmp_path)
    with capsys.disabled():
        _report("model files", result, tmp_path)
    counts = result["counts"]
    assert result["crashes"] == []
    assert sum(counts.values()) == CASES >= 500
    # both paths ran: refused models and diagnosed ones
    assert counts["broken model"] > 100 and counts.get("exit 0", 0) + counts.get("exit 1", 0) > 50
    assert result["peak_kb"] < PEAK_MB * 1024


def test_fuzz_bus_logs_through_the_log_reader(tmp_path, capsys):
    result = _in_child("logs", tmp_path)
    with capsys.disabled():
        _report("bus logs", result, tmp_path)
    assert result["crashes"] == []
    assert sum(result["counts"].values()) == CASES >= 500
    assert result["peak_kb"] < PEAK_MB * 1024


def test_libyaml_composes_what_pyyaml_does():
    """The fast path (libyaml's parser under the bounded composer) gives the
    reference's nodes wherever PyYAML's own parser accepts a mutated model.
    libyaml accepts a few things PyYAML's scanner refuses (a tab inside a
    plain scalar, ``? `` inside a flow one): those load, with libyaml's nodes."""
    rng = random.Random(13)
    base = ROBOT.read_bytes()
    words = sorted(set(re.findall(rb"[A-Za-z_][\w.]*", base)))
    counts: Counter = Counter()
    for _ in range(300):
        text = mutate(rng, base, words).decode("utf-8", errors="replace").replace("\0", "")
        fast, reference = _outcome(lambda: compose(text)), _outcome(lambda: compose(text, fast=False))
        if fast == reference:
            counts["same"] += 1
        else:
            assert _refused(reference) and not _refused(fast), (fast, reference)
            counts["libyaml only"] += 1
    assert counts["same"] > 250 and counts["same"] + counts["libyaml only"] == 300


def _refused(outcome: object) -> bool:
    return isinstance(outcome, tuple) and isinstance(outcome[0], str)


def _outcome(compose_it: Callable[[], object]) -> object:
    try:
        return _dump(compose_it())
    except Exception as exc:  # noqa: BLE001 - the verdict is compared
        return type(exc).__name__, str(exc)


def _dump(node) -> object:
    if node is None:
        return None
    mark = (node.start_mark.line, node.start_mark.column, node.tag)
    if isinstance(node.value, str):
        return mark, node.value
    if node.id == "mapping":
        return mark, [(_dump(k), _dump(v)) for k, v in node.value]
    return mark, [_dump(item) for item in node.value]
