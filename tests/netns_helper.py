"""The init of a private namespace for the system tests.

Run as (:func:`wrap` builds this argv; :func:`unavailable` says why it
cannot run here)::

    unshare --net --pid --fork --mount-proc --kill-child -- \\
        python tests/netns_helper.py [--report FILE] -- CMD ARGS...

It is PID 1 of a fresh PID namespace (so the agent inside sees only the
processes of its own robot, never those of another robot running on the
machine at the same time, which it would otherwise find by command line and
adopt), and, with ``CANDIAG_DEMO_NETNS=1`` in its environment, of a network
namespace whose loopback it brings up with multicast on (as the demo does).
It runs CMD, forwards SIGINT and SIGTERM to it, reaps every orphan, and once
CMD has ended writes to FILE, as JSON, the processes that are still there
(``[{"pid", "name", "cmdline"}]``: what CMD left behind) before it kills them
(the namespace ends with it anyway) and exits with CMD's status.

Only ``unshare``, ``ip`` and the loopback interface are used: nothing leaves
the namespace.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time

#: How long processes may take to finish exiting after CMD ended.
LINGER_S = 1.0
#: The environment variable that tells the demo (and this helper) that the
#: network namespace is private (candiag.demo.environment.NETNS_ENV).
NETNS_ENV = "CANDIAG_DEMO_NETNS"


def unavailable() -> str | None:
    """Why the namespaces cannot be made here, or None."""
    import shutil

    if os.geteuid() != 0:
        return "private network and PID namespaces need root"
    for tool in ("unshare", "ip", "nsenter"):
        if shutil.which(tool) is None:
            return f"the {tool} command is missing"
    probe = subprocess.run(["unshare", "--net", "--pid", "--fork", "--mount-proc", "--kill-child",
                            "--", "true"], capture_output=True, text=True, timeout=30)
    if probe.returncode != 0:
        return f"unshare --net --pid failed: {probe.stderr.strip()}"
    return None


def wrap(cmd: list[str], *, report: str | os.PathLike[str] | None = None,
         net: bool = True) -> list[str]:
    """``cmd`` run by this helper as PID 1 of a private PID namespace (and,
    with ``net``, a private network namespace). The namespace dies with the
    ``unshare`` process, even when that is killed (``--kill-child``). With
    ``net``, pass ``NETNS_ENV=1`` in the environment so that the loopback
    is set up and the demo runs on it without re-executing itself."""
    argv = ["unshare", *(["--net"] if net else []), "--pid", "--fork", "--mount-proc",
            "--kill-child", "--", sys.executable, os.path.abspath(__file__)]
    if report is not None:
        argv += ["--report", os.fspath(report)]
    return [*argv, "--", *cmd]


def _loopback() -> None:
    for cmd in (["ip", "link", "set", "lo", "up"], ["ip", "link", "set", "lo", "multicast", "on"],
                ["ip", "route", "add", "224.0.0.0/4", "dev", "lo"]):
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0 and "File exists" not in proc.stderr:
            sys.exit(f"netns_helper: {' '.join(cmd)} failed: {proc.stderr.strip()}")


def _reap(child: int) -> int | None:
    """Reap every ended process; CMD's exit status once it has ended."""
    status = None
    while True:
        try:
            pid, raw = os.waitpid(-1, os.WNOHANG)
        except ChildProcessError:
            return status
        if pid == 0:
            return status
        if pid == child:
            status = os.waitstatus_to_exitcode(raw)


def _others() -> list[dict]:
    import psutil

    out = []
    for proc in psutil.process_iter(["pid", "name", "cmdline", "status"]):
        info = proc.info
        if info["pid"] == os.getpid() or info["status"] == psutil.STATUS_ZOMBIE:
            continue
        out.append({"pid": info["pid"], "name": info["name"], "cmdline": info["cmdline"] or []})
    return out


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="netns_helper")
    parser.add_argument("--report", help="write the processes CMD left behind here (JSON)")
    parser.add_argument("cmd", nargs=argparse.REMAINDER)
    args = parser.parse_args(argv)
    cmd = args.cmd[1:] if args.cmd[:1] == ["--"] else args.cmd
    if not cmd:
        parser.error("no command")
    if os.environ.get(NETNS_ENV) == "1":
        _loopback()
    child = subprocess.Popen(cmd)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, _frame: child.send_signal(signum))
    status = None
    while status is None:
        status = _reap(child.pid)
        if status is None:
            time.sleep(0.02)
    deadline = time.monotonic() + LINGER_S
    left = _others()
    while left and time.monotonic() < deadline:
        time.sleep(0.05)
        _reap(-1)
        left = _others()
    if args.report:
        with open(args.report, "w", encoding="utf-8") as f:
            json.dump(left, f)
    for info in left:
        try:
            os.kill(info["pid"], signal.SIGKILL)
        except ProcessLookupError:
            pass
    return status


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
