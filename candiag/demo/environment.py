"""Where the demo's robot runs: the embedded default bus.

1. ``vcan0`` where the kernel has it (python-can ``socketcan``);
2. else a private network namespace whose only interface is loopback, with
   python-can's ``udp_multicast`` on it (the demo re-executes itself under
   ``unshare --net``; no frame leaves the namespace);
3. else a clear message of what is missing.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
from dataclasses import dataclass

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


def reexec_in_netns(argv: list[str]) -> int:
    """Run this demo again inside ``unshare --net``; its exit status."""
    env = dict(os.environ, **{NETNS_ENV: "1"})
    # a private network namespace (the bus) and PID namespace: the demo
    # sees only its own robot (no other robot's processes to adopt), and when
    # it ends, everything it started ends with it
    cmd = ["unshare", "--net", "--pid", "--fork", "--mount-proc", "--kill-child", "--",
           sys.executable, "-m", "candiag", *argv]
    try:
        return subprocess.call(cmd, env=env)
    except KeyboardInterrupt:
        return 130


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
