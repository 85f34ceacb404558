"""Local security (issue 12): what another user of the robot's computer
can no longer make a root agent do. Each behaviour is tested against a
real second user, ``nobody``, where it matters: a process run with
``subprocess(user="nobody")`` binds an impostor socket, plants a link,
runs a service's command line or writes a model.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import socket
import stat
import subprocess
import sys
import tempfile
import uuid
from pathlib import Path

import pytest

from candiag.agent.control import ControlServer, query
from candiag.agent.eventlog import EventLog, read_events
from candiag.cli import main
from candiag.errors import CandiagError
from candiag.model import load_model, parse_model
from candiag.model.trust import check_model_trust
from candiag.paths import open_append, private_dir, state_dir

from .conftest import MODELS, ROOT

NOBODY = 65534
#: a Python that nobody may run (the project's may sit in root's home)
PYTHON = next((p for p in ("/usr/bin/python3", "/bin/python3")
               if os.access(p, os.X_OK) and os.stat(p).st_mode & stat.S_IXOTH), None)
needs_root = pytest.mark.skipif(
    os.geteuid() != 0 or PYTHON is None,
    reason="a second user (nobody) needs root and a system /usr/bin/python3")


def as_nobody(code: str, *args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    """``python3 -c CODE ARGS`` run as nobody, to its end (candiag's pure
    modules importable)."""
    done = subprocess.run([PYTHON, "-c", code, *args], user="nobody", cwd="/",
                          env={**(env or os.environ), "PYTHONPATH": str(ROOT)},
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    return done


@pytest.fixture
def shared():
    """A directory like /tmp (1777: everyone may write, nobody may swap
    another's entry) that nobody can reach (pytest's tmp_path is 0700)."""
    path = Path(tempfile.mkdtemp(prefix="candiag-sec-", dir="/tmp"))
    os.chmod(path, 0o1777)
    yield path
    shutil.rmtree(path, ignore_errors=True)


# -- the control socket: what sits at --socket ----------------------------------------

def test_a_file_at_the_socket_path_is_never_removed(tmp_path):
    path = tmp_path / "precious.conf"
    path.write_text("keep me\n")
    with pytest.raises(CandiagError, match=r"exists and is not a socket: not removing it"):
        ControlServer(path, lambda req: {}).start()
    assert path.read_text() == "keep me\n"


def test_a_stale_socket_is_replaced_a_live_one_is_not(tmp_path):
    path = tmp_path / "c.sock"
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(str(path))
    stale.close()  # an agent killed with SIGKILL leaves this
    server = ControlServer(path, lambda req: {"pong": True} if req.get("cmd") == "ping" else {"n": 1})
    server.start()
    try:
        assert query(path, {"cmd": "status"}) == {"n": 1}
        with pytest.raises(CandiagError, match="another agent"):
            ControlServer(path, lambda req: {}).start()
        assert query(path, {"cmd": "status"}) == {"n": 1}  # still the first one's
    finally:
        server.stop()


# -- the client: whom candiag status believes -----------------------------------------

IMPOSTOR = """
import os, socket, sys
s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
s.bind(sys.argv[1])
os.chmod(sys.argv[1], 0o777)
s.listen(4)
print("ready", flush=True)
while True:
    c, _ = s.accept()
    c.recv(65536)
    c.sendall(sys.argv[2].encode() + b"\\n")
    c.close()
"""


@needs_root
def test_status_does_not_believe_an_impostor_run_as_nobody(shared, capsys):
    path = shared / "candiag.sock"
    healthy = json.dumps({"model": "robot", "healthy": True, "violated": [], "unknown": [],
                          "buses": [], "nodes": [], "services": [], "observers": []})
    impostor = subprocess.Popen([PYTHON, "-c", IMPOSTOR, str(path), healthy],
                                user="nobody", cwd="/", stdout=subprocess.PIPE, text=True)
    try:
        assert impostor.stdout.readline() == "ready\n"
        assert main(["status", "--socket", str(path), "--json"]) == 2
        out, err = capsys.readouterr()
        assert out == ""
        assert err == (f"error: not trusting the process on {path}: it runs as uid {NOBODY} "
                       f"(pid {impostor.pid}), neither this user (uid 0) nor root\n")
        # an agent starting there takes the impostor's socket for a stale one
        server = ControlServer(path, lambda req: {"mine": True})
        server.start()
        try:
            assert query(path, {"cmd": "status"}) == {"mine": True}
        finally:
            server.stop()
    finally:
        impostor.kill()
        impostor.wait()


@pytest.mark.parametrize("answer, message", [
    ([1, 2], "sent no valid answer (a JSON object): '[1, 2]'"),
    ({"healthy": "yes"}, "sent a malformed report: 'healthy' is 'yes', not true or false"),
    ({"healthy": True}, "sent a malformed report: KeyError 'model'"),
])
def test_a_malformed_answer_is_an_error_not_a_traceback(tmp_path, capsys, answer, message):
    path = tmp_path / "c.sock"
    server = ControlServer(path, lambda req: answer)
    server.start()
    try:
        assert main(["status", "--socket", str(path)]) == 2
    finally:
        server.stop()
    out, err = capsys.readouterr()
    assert out == ""
    assert err == f"error: the agent on {path} {message}\n"


@needs_root
def test_without_xdg_runtime_dir_a_user_s_socket_is_in_a_private_directory(shared):
    """As nobody, without XDG_RUNTIME_DIR: TMPDIR/candiag-65534/candiag.sock,
    the directory made 0700; one planted by another user is refused."""
    code = ("import os, sys; os.environ.pop('XDG_RUNTIME_DIR', None); os.environ.pop('CANDIAG_SOCKET', None)\n"
            "from candiag.agent.control import ControlServer, default_socket_path\n"
            "path = default_socket_path(); server = ControlServer(path, lambda r: {})\n"
            "server.start(); print(path, oct(os.stat(path.parent).st_mode & 0o7777)); server.stop()")
    env = {**os.environ, "TMPDIR": str(shared)}
    done = as_nobody(code, env=env)
    assert done.stdout == f"{shared}/candiag-{NOBODY}/candiag.sock 0o700\n", done.stderr
    # root's private directory, made first by nobody, is not root's
    as_nobody("import os, sys; os.mkdir(sys.argv[1], 0o700)", str(shared / "candiag-0"))
    with pytest.raises(CandiagError, match=rf"candiag-0 should be a private directory "
                                           rf"\(mode 0700, owner uid 0\) but has mode 0700, owner "
                                           rf"uid {NOBODY}"):
        private_dir(shared / "candiag-0")


# -- the server: slow and idle clients ------------------------------------------------

def test_two_hundred_idle_connections_do_not_keep_status_from_its_answer(tmp_path):
    path = tmp_path / "c.sock"
    server = ControlServer(path, lambda req: {"ok": True})
    server.start()
    idle = []
    try:
        for _ in range(200):
            s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            s.connect(str(path))  # (blocking: waits while the backlog is full)
            s.settimeout(10)
            idle.append(s)
        assert query(path, {"cmd": "status"}, timeout=10) == {"ok": True}
        for s in idle:  # each is dropped: too slow, or pushed out by a newer one
            assert s.recv(100) == b""
        assert server.dropped >= 200
    finally:
        for s in idle:
            s.close()
        server.stop()


def test_a_slow_client_and_one_that_never_reads_do_not_block_another(tmp_path):
    path = tmp_path / "c.sock"
    big = {"blob": "x" * (4 << 20)}  # more than a socket buffer holds
    server = ControlServer(path, lambda req: big if req.get("cmd") == "big" else {"ok": True})
    server.start()
    slow = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    deaf = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        slow.connect(str(path))
        slow.sendall(b'{"cmd": "sta')  # and never the rest
        deaf.connect(str(path))
        deaf.sendall(b'{"cmd": "big"}\n')  # and never reads the answer
        assert query(path, {"cmd": "status"}, timeout=10) == {"ok": True}
        slow.settimeout(10)
        assert slow.recv(100) == b""  # dropped
    finally:
        slow.close()
        deaf.close()
        server.stop()


# -- the event log and the log directory ------------------------------------------------

def _plant_link(shared: Path, name: str) -> tuple[Path, Path]:
    """A file of root's, and a link to it that nobody made at
    ``shared/theirs/NAME``, in nobody's own directory: there the kernel's
    protected_symlinks (which guards sticky directories like /tmp) does
    not stop a root process from following it."""
    target = shared / "root-owned"
    target.write_text("root's\n")
    link = shared / "theirs" / name
    as_nobody("import os, sys; os.mkdir(os.path.dirname(sys.argv[2]), 0o755); "
              "os.symlink(sys.argv[1], sys.argv[2])", str(target), str(link))
    return target, link


@needs_root
def test_a_link_planted_by_nobody_is_not_followed(shared):
    target, log = _plant_link(shared, "events.jsonl")
    with pytest.raises(CandiagError, match=rf"refusing the event log {log}: directory "
                                           rf"{log.parent} is owned by uid {NOBODY}"):
        EventLog(log)
    with pytest.raises(OSError) as info:  # and O_NOFOLLOW at every open
        open_append(log)
    assert info.value.errno == errno.ELOOP
    assert target.read_text() == "root's\n"
    # a link at the path itself, in a directory of root's
    os.symlink(target, shared / "events.jsonl")
    with pytest.raises(CandiagError, match=rf"refusing the event log {shared}/events.jsonl: "
                                           rf"{shared}/events.jsonl is a symbolic link"):
        EventLog(shared / "events.jsonl")
    assert target.read_text() == "root's\n"


@needs_root
def test_a_directory_of_nobody_s_or_open_to_all_is_refused(shared, robot):
    from candiag.agent.runner import Agent

    theirs = shared / "theirs"
    as_nobody("import os, sys; os.mkdir(sys.argv[1], 0o755)", str(theirs))
    with pytest.raises(CandiagError, match=rf"refusing the event log {theirs}/e.jsonl: directory "
                                           rf"{theirs} is owned by uid {NOBODY} \(mode 0755\)"):
        EventLog(theirs / "e.jsonl")
    open_dir = shared / "open"
    open_dir.mkdir()
    os.chmod(open_dir, 0o777)
    with pytest.raises(CandiagError, match=rf"directory {open_dir} is writable by others without "
                                           rf"the sticky bit \(mode 0777\)"):
        EventLog(open_dir / "sub" / "e.jsonl")
    with pytest.raises(CandiagError, match=rf"refusing the log directory {theirs}: directory "
                                           rf"{theirs} is owned by uid {NOBODY}"):
        Agent(robot, event_log=shared / "ok" / "e.jsonl", socket_path=None, log_dir=theirs)
    # a sticky directory open to all (/tmp) is fine: nobody can swap root's entries there
    log = EventLog(shared / "e.jsonl")
    log.append("started", {})
    log.close()
    assert [e["event"] for e in read_events(shared / "e.jsonl")] == ["started"]


@needs_root
def test_a_service_log_link_planted_by_nobody_fails_the_start(shared):
    from candiag.supervisor import StartError
    from candiag.supervisor.os_effects import OsEffects
    from candiag.supervisor.process import ProcessService

    target, link = _plant_link(shared, "svc.log")
    model = parse_model(f"services:\n  svc:\n    run: [{sys.executable}, -c, 'pass']\n")
    service = ProcessService(model.components["svc"], effects=OsEffects(),
                             log_dir=str(link.parent))
    with pytest.raises(StartError, match="Too many levels of symbolic links"):
        service.start()
    assert target.read_text() == "root's\n"


def test_the_default_state_directory(monkeypatch):
    if os.geteuid() == 0:
        assert state_dir() == Path("/var/lib/candiag")
    else:
        monkeypatch.setenv("XDG_STATE_HOME", "/somewhere/state")
        assert state_dir() == Path("/somewhere/state/candiag")
    run = subprocess.run([sys.executable, "-m", "candiag", "run", "--help"], capture_output=True,
                         text=True, timeout=60, env={**os.environ, "COLUMNS": "200"})
    assert f"(default: {state_dir() / 'events.jsonl'})" in run.stdout
    assert f"(default: {state_dir() / 'logs'})" in run.stdout


@needs_root
def test_a_user_s_state_directory_follows_xdg_state_home():
    code = "from candiag.paths import state_dir; print(state_dir())"
    done = as_nobody(code, env={**os.environ, "XDG_STATE_HOME": "/nonexistent/state"})
    assert done.stdout == "/nonexistent/state/candiag\n", done.stderr


# -- services adopted by command line -----------------------------------------------------

@needs_root
@pytest.mark.parametrize("backend", ["process", "observe"])
def test_a_process_of_nobody_s_is_not_taken_for_the_service(tmp_path, backend):
    from candiag.sources.processes import ProcessSource
    from candiag.supervisor.observe import ObservedService
    from candiag.supervisor.os_effects import OsEffects
    from candiag.supervisor.process import ProcessService

    argv = [PYTHON, "-c", "import time; time.sleep(120)", f"candiag-test-{uuid.uuid4().hex}"]
    service_yaml = (f"services:\n  svc:\n    backend: {backend}\n    run: {json.dumps(argv)}\n")
    backends = {"process": ProcessService, "observe": ObservedService}

    def adopted(yaml_text: str) -> tuple[int | None, int | None]:
        model = parse_model(yaml_text)
        service = backends[backend](model.components["svc"], effects=OsEffects(),
                                    log_dir=str(tmp_path))
        sample = ProcessSource(model).sample(0.0)["svc"]
        return service.pid(), None if sample is None else sample.pid

    theirs = subprocess.Popen(argv, user="nobody", cwd="/")
    try:
        assert adopted(service_yaml) == (None, None)
        assert adopted(service_yaml + "    user: nobody\n") == (theirs.pid, theirs.pid)
    finally:
        theirs.kill()
        theirs.wait()
    ours = subprocess.Popen(argv, cwd="/")  # the agent's own user's: taken
    try:
        assert adopted(service_yaml) == (ours.pid, ours.pid)
    finally:
        ours.kill()
        ours.wait()


def test_an_unknown_user_in_the_model_is_a_clear_error():
    from candiag.supervisor import SupervisorError
    from candiag.supervisor.os_effects import RecordingEffects
    from candiag.supervisor.process import ProcessService

    model = parse_model("services:\n  svc:\n    run: [svc]\n    user: no-such-user\n")
    with pytest.raises(SupervisorError, match="unknown user: service=svc user=no-such-user"):
        ProcessService(model.components["svc"], effects=RecordingEffects(), log_dir="logs")


# -- who may write the model -----------------------------------------------------------------

@pytest.fixture
def model_dir():
    """models/robot.yaml and its EDS files in a directory of root's (0755)."""
    path = Path(tempfile.mkdtemp(prefix="candiag-model-", dir="/tmp"))
    os.chmod(path, 0o755)
    shutil.copy(MODELS / "robot.yaml", path / "robot.yaml")
    shutil.copytree(MODELS / "eds", path / "eds")
    yield path
    shutil.rmtree(path, ignore_errors=True)


def _trust(path: Path) -> None:
    check_model_trust(path, load_model(path))


def test_a_model_only_its_user_or_root_can_write_is_trusted(model_dir):
    _trust(model_dir / "robot.yaml")


def test_a_model_or_eds_writable_by_others_is_refused_saying_which_and_what_mode(model_dir):
    model = model_dir / "robot.yaml"
    uid = os.geteuid()
    os.chmod(model, 0o666)
    with pytest.raises(CandiagError) as info:
        _trust(model)
    assert str(info.value) == (f"refusing the model {model}: its commands would run as uid {uid}, "
                               f"but {model} is writable by others (mode 0666) (chmod go-w or "
                               f"chown it; --trust-model for development)")
    os.chmod(model, 0o644)
    eds = model_dir / "eds" / "drive.eds"
    os.chmod(eds, 0o664)
    with pytest.raises(CandiagError, match=rf"but {eds} is writable by others \(mode 0664\)"):
        _trust(model)
    os.chmod(eds, 0o644)
    os.chmod(model_dir, 0o777)
    with pytest.raises(CandiagError, match=rf"but directory {model_dir} is writable by others "
                                           rf"without the sticky bit \(mode 0777\)"):
        _trust(model)


@needs_root
def test_a_model_written_by_nobody_is_refused_unless_trusted(shared, tmp_path, capsys):
    model = shared / "robot.yaml"
    as_nobody("import sys; open(sys.argv[2], 'w').write(open(sys.argv[1]).read())",
              str(MODELS / "robot.yaml"), str(model))
    shutil.copytree(MODELS / "eds", shared / "eds")
    assert stat.S_IMODE(os.stat(model).st_mode) & 0o022 == 0  # only its owner, nobody, writes it
    taken = tmp_path / "taken"
    taken.write_text("not a socket\n")
    argv = ["run", str(model), "--event-log", str(tmp_path / "e.jsonl"),
            "--log-dir", str(tmp_path / "logs"), "--socket", str(taken)]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: refusing the model {model}: its commands would run as uid 0, "
                          f"but {model} is owned by uid {NOBODY} (mode 0")
    # --trust-model: past the check (it stops at the socket path taken by a file, kept)
    assert main([*argv, "--trust-model"]) == 2
    err = capsys.readouterr().err
    assert f"error: {taken} exists and is not a socket: not removing it" in err
    assert taken.read_text() == "not a socket\n"


# -- the demo's control socket --------------------------------------------------------------

def test_inject_and_status_find_the_demo_in_its_private_directory(tmp_path, monkeypatch, capsys):
    from candiag.demo.run import demo_socket_path

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path / "no-agent-here"))
    monkeypatch.delenv("CANDIAG_SOCKET", raising=False)
    path = demo_socket_path()
    assert path == tmp_path / f"candiag-{os.geteuid()}" / "demo.sock"
    requests = []
    report = {"model": "robot", "healthy": True, "violated": [], "unknown": [], "buses": [],
              "nodes": [], "services": [], "observers": []}

    def control(request: dict) -> dict:  # the demo's protocol: inject, status
        requests.append(request)
        return report if request["cmd"] == "status" else {"injected": request.get("fault")}

    server = ControlServer(path, control)
    server.start()
    try:
        assert stat.S_IMODE(os.stat(path.parent).st_mode) == 0o700
        assert main(["inject", "kill-worldmodel"]) == 0
        assert main(["status", "--json"]) == 0
    finally:
        server.stop()
    assert requests == [{"cmd": "inject", "fault": "kill-worldmodel"}, {"cmd": "status"}]
    out = capsys.readouterr().out
    assert out.startswith("injected: kill-worldmodel\n")
    assert json.loads(out.split("\n", 1)[1]) == report
