"""Where the demo's robot runs: the embedded default bus.

1. ``vcan0`` where the kernel has it (python-can ``socketcan``);
2. else a private network namespace whose only interface is loopback, with
   python-can's ``udp_multicast`` on it (the demo re-executes itself under
   ``unshare --net``; no frame leaves the namespace);
3. else a clear message of what is missing.

A re-executed child never outlives the process that started it:
:func:`run_child` forwards SIGINT, SIGTERM and SIGHUP to it as SIGINT, and
has the kernel kill ``unshare`` should the parent die (PR_SET_PDEATHSIG);
the child, in :func:`end_with_parent`, takes SIGTERM and SIGHUP as it takes
SIGINT and gets SIGINT when ``unshare`` dies, so that it ends as Ctrl-C
ends it: the agent stops, the robot's services are stopped.
"""

from __future__ import annotations

import ctypes
import functools
import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
from dataclasses import dataclass
from typing import Any

logger = logging.getLogger(__name__)

NETNS_ENV = "CANDIAG_DEMO_NETNS"
MULTICAST_GROUP = "239.74.163.2"


@dataclass(frozen=True)
class BusChoice:
    interface: str
    channel: str
    where: str  # for people


def vcan0_usable() -> bool:
    if not hasattr(socket, "AF_CAN") or not os.path.exists("/sys/class/net/vcan0"):
        return False
    try:
        sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
        try:
            sock.bind(("vcan0",))
        finally:
            sock.close()
        return True
    except OSError:
        return False


def in_private_netns() -> bool:
    return os.environ.get(NETNS_ENV) == "1"


def can_unshare() -> str | None:
    """Why a private network namespace cannot be made, or None if it can."""
    if shutil.which("unshare") is None:
        return "the unshare command (util-linux) is missing"
    if shutil.which("ip") is None:
        return "the ip command (iproute2) is missing"
    if os.geteuid() != 0:
        return "making a private network namespace needs root"
    return None


def choose() -> BusChoice | None:
    if vcan0_usable():
        return BusChoice("socketcan", "vcan0", "vcan0 (socketcan)")
    if in_private_netns():
        return BusChoice("udp_multicast", MULTICAST_GROUP,
                         f"udp_multicast {MULTICAST_GROUP} in a private network namespace")
    return None


#: ``unshare`` with a private network namespace (the bus) and PID namespace:
#: the child sees only its own robot (no other robot's processes to adopt),
#: and when it ends, everything it started ends with it
UNSHARE = ["unshare", "--net", "--pid", "--fork", "--mount-proc", "--kill-child", "--"]
#: how long the child may take to end after the SIGINT of a timeout
CHILD_GRACE_S = 30.0
#: the signals that end a re-executed child as Ctrl-C does
ENDING_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)

PR_SET_PDEATHSIG = 1
_prctl: Any = None


def die_with_parent(signum: int, parent: int | None = None) -> None:
    """Have the kernel send ``signum`` to this process when its parent
    dies (PR_SET_PDEATHSIG); at once if ``parent`` is gone already."""
    global _prctl
    if _prctl is None:
        _prctl = ctypes.CDLL(None, use_errno=True).prctl
    if _prctl(PR_SET_PDEATHSIG, int(signum), 0, 0, 0) != 0:
        err = ctypes.get_errno()
        raise OSError(err, f"prctl(PR_SET_PDEATHSIG): {os.strerror(err)}")
    if parent is not None and os.getppid() != parent:
        os.kill(os.getpid(), signum)


def end_with_parent() -> None:
    """In the re-executed child (the main thread): SIGTERM and SIGHUP end
    it as SIGINT does (KeyboardInterrupt), the first of them only (a Ctrl-C
    reaches it from the terminal and from the parent, and a second one must
    not break the clean-up), and the death of its parent sends it SIGINT."""
    state = {"ending": False}

    def interrupt(signum: int, _frame: Any) -> None:
        if state["ending"]:
            logger.debug("already ending: signal=%s", signal.Signals(signum).name)
            return
        state["ending"] = True
        raise KeyboardInterrupt

    for sig in ENDING_SIGNALS:
        signal.signal(sig, interrupt)
    # (PID 1 of a namespace sees its parent as pid 0: a parent gone already
    # cannot be told from one still there; run_child's kernel kill covers it)
    die_with_parent(signal.SIGINT)


def run_child(cmd: list[str], *, env: dict[str, str] | None = None, cwd: Any = None,
              capture: bool = False, timeout: float | None = None) -> subprocess.CompletedProcess:
    """Run ``cmd`` (``unshare ... -- CHILD``) to its end, the child ending
    with this process: SIGINT, SIGTERM and SIGHUP here reach the child as
    SIGINT, and ``cmd`` is killed by the kernel if this process dies
    (``unshare --kill-child`` then ends the child). With ``timeout`` the
    child gets SIGINT then and :class:`subprocess.TimeoutExpired` is raised
    once it ended (killed after :data:`CHILD_GRACE_S`)."""
    pipe = subprocess.PIPE if capture else None
    proc = subprocess.Popen(cmd, env=env, cwd=cwd, stdout=pipe, stderr=pipe,
                            text=True if capture else None,
                            preexec_fn=functools.partial(die_with_parent, signal.SIGKILL,
                                                         os.getpid()))
    old = {}
    try:
        for sig in ENDING_SIGNALS:
            old[sig] = signal.signal(sig, lambda *_: interrupt_child(proc))
    except ValueError:  # not the main thread: no forwarding, the kernel still ends it
        old.clear()
    try:
        try:
            out, err = proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            interrupt_child(proc)
            try:
                out, err = proc.communicate(timeout=CHILD_GRACE_S)
            except subprocess.TimeoutExpired:
                proc.kill()  # unshare: --kill-child takes its child along
                out, err = proc.communicate()
            raise subprocess.TimeoutExpired(cmd, timeout or 0.0, out, err) from None
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return subprocess.CompletedProcess(cmd, proc.returncode, out, err)


def interrupt_child(proc: subprocess.Popen) -> None:
    """SIGINT to the child that ``unshare`` (``proc``) forked, PID 1 of the
    namespace (it ignores SIGTERM without a handler, as every init does);
    before it exists, ``unshare`` is killed (and its child with it)."""
    import psutil

    try:
        children = psutil.Process(proc.pid).children()
    except psutil.NoSuchProcess:
        return
    if not children:
        proc.kill()
    for child in children:
        try:
            child.send_signal(signal.SIGINT)
        except psutil.NoSuchProcess:
            pass


def reexec_in_netns(argv: list[str]) -> int:
    """Run this demo again inside ``unshare --net``; its exit status."""
    env = dict(os.environ, **{NETNS_ENV: "1"})
    return run_child([*UNSHARE, sys.executable, "-m", "candiag", *argv], env=env).returncode


def setup_loopback() -> None:
    """Inside the namespace: loopback up, multicast on, the multicast route."""
    for cmd in (["ip", "link", "set", "lo", "up"], ["ip", "link", "set", "lo", "multicast", "on"],
                ["ip", "route", "add", "224.0.0.0/4", "dev", "lo"]):
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0 and "File exists" not in proc.stderr:
            raise OSError(f"{' '.join(cmd)} failed: {proc.stderr.strip()}")


def missing_message(reason: str) -> str:
    return ("error: the demo needs a CAN bus for several processes: no vcan0 here, and "
            f"{reason}.\n  Ways out: sudo ./vcan_setup.sh on a kernel with vcan, then "
            "candiag demo; or run the demo as root (it makes a private network namespace with "
            "python-can's udp_multicast); or candiag demo --offline (no robot, the model only).")
