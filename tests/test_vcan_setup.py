"""vcan_setup.sh: usage, the not-root and no-vcan paths on this machine, the
create / idempotent / --down flow against a recording fake ``ip`` (and for
real where the kernel has vcan)."""

from __future__ import annotations

import os
import shutil
import subprocess
import uuid
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "vcan_setup.sh"
IP = shutil.which("ip")
IS_ROOT = os.geteuid() == 0
SETPRIV = shutil.which("setpriv")
NOBODY = ["--reuid=65534", "--regid=65534", "--clear-groups"]

WAYS_OUT = """\
  Ways out: boot a kernel built with CONFIG_CAN_VCAN (=y, or =m and then
  'modprobe vcan'); run the SocketCAN tests in the project's VM runner (a kernel
  with vcan under qemu); or, with no SocketCAN at all, use python-can's
  udp_multicast interface inside a private network namespace (unshare --net).
"""

needs_root = pytest.mark.skipif(not IS_ROOT, reason="the script stops at its root check first")


def run(*args: str, prefix: tuple[str, ...] = (), env: dict[str, str] | None = None,
        ) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*prefix, str(SCRIPT), *args], capture_output=True, text=True,
                          timeout=30, env=env, check=False)


def _link_exists(name: str) -> bool:
    assert IP is not None
    return subprocess.run([IP, "link", "show", "dev", name], capture_output=True,
                          check=False).returncode == 0


def _host_has_vcan() -> bool:
    if not (IS_ROOT and IP):
        return False
    probe = f"cdprobe{os.getpid() % 10000}"
    made = subprocess.run([IP, "link", "add", "dev", probe, "type", "vcan"],
                          capture_output=True, check=False).returncode == 0
    if made:
        subprocess.run([IP, "link", "delete", "dev", probe], capture_output=True, check=True)
    return made


def _vcan_module_loadable() -> bool:
    modprobe = shutil.which("modprobe")
    return bool(IS_ROOT and modprobe) and subprocess.run(
        [modprobe, "--dry-run", "--quiet", "vcan"], capture_output=True, check=False).returncode == 0


#: The script can make a vcan here: the kernel has the type, or a module to load.
HAS_VCAN = _host_has_vcan() or _vcan_module_loadable()


# -- usage ----------------------------------------------------------------------------
def test_help_prints_usage_and_exit_codes():
    for flag in ("-h", "--help"):
        result = run(flag)
        assert (result.returncode, result.stderr) == (0, "")
        assert result.stdout.startswith("usage: vcan_setup.sh [NAME...]")
        assert "Exit codes: 0 done, 2 usage, 3 not root, 4 no ip command" in result.stdout


def test_unknown_option_is_a_usage_error():
    result = run("--bogus")
    assert (result.returncode, result.stdout) == (2, "")
    first, *rest = result.stderr.splitlines()
    assert first == "vcan_setup.sh: unknown option --bogus"
    assert rest[0].startswith("usage: vcan_setup.sh")


def test_bad_interface_name_is_a_usage_error():
    result = run("--down", "vcan0", "much-too-long-name0")
    assert (result.returncode, result.stdout) == (2, "")
    assert result.stderr == ("vcan_setup.sh: bad interface name 'much-too-long-name0' "
                             "(1 to 15 of A-Z a-z 0-9 _ . -)\n")


# -- permissions ------------------------------------------------------------------------
def _as_nobody() -> tuple[str, ...]:
    """Run as a real unprivileged user: as nobody through setpriv when the
    tests run as root (uid change drops every capability), else as we are."""
    if not IS_ROOT:
        return ()
    if SETPRIV is None:
        pytest.skip("setpriv (util-linux) is needed to drop root")
    return (SETPRIV, *NOBODY)


def test_not_root_is_told_to_use_sudo():
    result = run(prefix=_as_nobody())
    assert (result.returncode, result.stdout) == (3, "")
    assert result.stderr == ("vcan_setup.sh: must run as root (CAP_NET_ADMIN) to create vcan0: "
                             f"try sudo {SCRIPT}\n")
    result = run("--down", "vcan1", "vcan2", prefix=_as_nobody())
    assert result.returncode == 3
    assert result.stderr == ("vcan_setup.sh: must run as root (CAP_NET_ADMIN) to remove vcan1 "
                             f"vcan2: try sudo {SCRIPT} --down vcan1 vcan2\n")


@needs_root
@pytest.mark.skipif(SETPRIV is None or IP is None, reason="needs setpriv and ip")
def test_non_root_with_cap_net_admin_gets_past_the_root_check():
    # "lo" exists in every namespace and is no vcan: the script stops there, touching nothing.
    result = run("lo", prefix=(SETPRIV, *NOBODY, "--inh-caps=+net_admin", "--ambient-caps=+net_admin"))
    assert (result.returncode, result.stderr) == (
        6, "vcan_setup.sh: lo exists and is not a vcan interface: leaving it alone\n")


@needs_root
@pytest.mark.skipif(IP is None, reason="needs ip")
def test_a_non_vcan_interface_is_never_touched():
    result = run("lo")
    assert (result.returncode, result.stderr) == (
        6, "vcan_setup.sh: lo exists and is not a vcan interface: leaving it alone\n")
    result = run("--down", "lo")
    assert (result.returncode, result.stderr) == (
        6, "vcan_setup.sh: lo is not a vcan interface: not removing it\n")
    assert _link_exists("lo")


@needs_root
def test_missing_ip_command(tmp_path):
    empty = tmp_path / "bin"
    empty.mkdir()
    result = subprocess.run(["/bin/bash", str(SCRIPT)], capture_output=True, text=True,
                            timeout=30, env={"PATH": str(empty)}, check=False)
    assert (result.returncode, result.stdout) == (4, "")
    assert result.stderr == ("vcan_setup.sh: the 'ip' command is missing: install iproute2 "
                             "(apt-get install iproute2)\n")


# -- a kernel without vcan (this machine) ---------------------------------------------------
@needs_root
@pytest.mark.skipif(IP is None, reason="needs ip")
@pytest.mark.skipif(HAS_VCAN, reason="this kernel has vcan")
def test_kernel_without_vcan_names_the_cause_and_the_ways_out():
    name = f"cdt{uuid.uuid4().hex[:8]}"
    try:
        result = run(name)
    finally:
        if _link_exists(name):  # only if the probe above was wrong
            subprocess.run([IP, "link", "delete", "dev", name], check=False)
    assert (result.returncode, result.stdout) == (5, "")
    first, rest = result.stderr.split("\n", 1)
    assert first.startswith(f"vcan_setup.sh: no vcan support in this kernel ({os.uname().release}): "
                            f"'ip link add dev {name} type vcan' says \"Error: Unknown device type.\", and ")
    if not Path("/lib/modules", os.uname().release).is_dir():
        assert first.endswith(f"; there are no kernel modules (no /lib/modules/{os.uname().release}).")
    assert rest == WAYS_OUT
    assert not _link_exists(name)


# -- the flow, against a recording fake ip ------------------------------------------------------
FAKE_IP = """\
#!/bin/bash
# A recording fake of iproute2's ip: links are files under $FAKE_STATE/links.
set -u
s=$FAKE_STATE
printf 'ip %s\\n' "$*" >>"$s/log"
a=("$@")
case "$*" in
    "-details -oneline link show dev "*)
        [[ -e $s/links/${a[5]} ]] || { echo "Device \\"${a[5]}\\" does not exist." >&2; exit 1; }
        echo "5: ${a[5]}: <NOARP> mtu 72 qdisc noop state DOWN \\    link/can \\    $(cat "$s/links/${a[5]}") addrgenmode eui64" ;;
    "link add dev "*" type vcan")
        [[ -e $s/vcan_loaded ]] || { echo "Error: Unknown device type." >&2; exit 2; }
        echo vcan >"$s/links/${a[3]}" ;;
    "link set dev "*" up") [[ -e $s/links/${a[3]} ]] ;;
    "link delete dev "*) rm "$s/links/${a[3]}" ;;
    *) echo "fake ip: unexpected: $*" >&2; exit 99 ;;
esac
"""
FAKE_MODPROBE = """\
#!/bin/bash
printf 'modprobe %s\\n' "$*" >>"$FAKE_STATE/log"
[[ -e $FAKE_STATE/module_present ]] || { echo "modprobe: FATAL: Module vcan not found." >&2; exit 1; }
touch "$FAKE_STATE/vcan_loaded"
"""


@pytest.fixture
def fake(tmp_path):
    """PATH with a fake ip and modprobe first; returns (env, state dir)."""
    bin_dir, state = tmp_path / "bin", tmp_path / "state"
    bin_dir.mkdir()
    (state / "links").mkdir(parents=True)
    for name, text in (("ip", FAKE_IP), ("modprobe", FAKE_MODPROBE)):
        (bin_dir / name).write_text(text)
        (bin_dir / name).chmod(0o755)
    env = {**os.environ, "PATH": f"{bin_dir}:{os.environ.get('PATH', '/usr/bin:/bin')}",
           "FAKE_STATE": str(state)}
    return env, state


def _log(state: Path) -> list[str]:
    path = state / "log"
    lines = path.read_text().splitlines() if path.exists() else []
    path.unlink(missing_ok=True)
    return lines


@needs_root
def test_create_is_idempotent_and_down_removes(fake):
    env, state = fake
    (state / "vcan_loaded").touch()
    result = run("vcan0", "vcan1", env=env)
    assert (result.returncode, result.stdout, result.stderr) == (
        0, "created: vcan0 (up)\ncreated: vcan1 (up)\n", "")
    assert _log(state) == [
        "ip -details -oneline link show dev vcan0", "ip link add dev vcan0 type vcan",
        "ip link set dev vcan0 up",
        "ip -details -oneline link show dev vcan1", "ip link add dev vcan1 type vcan",
        "ip link set dev vcan1 up"]
    result = run(env=env)  # vcan0 by default, already there
    assert (result.returncode, result.stdout) == (0, "up: vcan0 (already existed)\n")
    assert _log(state) == ["ip -details -oneline link show dev vcan0", "ip link set dev vcan0 up"]
    result = run("--down", "vcan0", "vcan1", env=env)
    assert (result.returncode, result.stdout) == (0, "removed: vcan0\nremoved: vcan1\n")
    result = run("--down", env=env)
    assert (result.returncode, result.stdout) == (0, "absent: vcan0 (nothing to remove)\n")
    assert not list((state / "links").iterdir())


@needs_root
def test_missing_vcan_type_loads_the_module_and_retries(fake):
    env, state = fake
    (state / "module_present").touch()
    result = run(env=env)
    assert (result.returncode, result.stdout, result.stderr) == (0, "created: vcan0 (up)\n", "")
    assert _log(state) == [
        "ip -details -oneline link show dev vcan0", "ip link add dev vcan0 type vcan",
        "modprobe vcan", "ip link add dev vcan0 type vcan", "ip link set dev vcan0 up"]


@needs_root
def test_module_that_does_not_load_is_reported(fake):
    env, state = fake
    result = run(env=env)
    assert result.returncode == 5
    first, rest = result.stderr.split("\n", 1)
    assert first.startswith("vcan_setup.sh: no vcan support in this kernel (")
    assert ("'ip link add dev vcan0 type vcan' says \"Error: Unknown device type.\", and "
            "'modprobe vcan' failed: modprobe: FATAL: Module vcan not found.") in first
    assert rest == WAYS_OUT
    assert "ip link set dev vcan0 up" not in _log(state)


# -- for real, where the kernel has vcan ---------------------------------------------------------
@pytest.mark.socketcan
@pytest.mark.skipif(not HAS_VCAN, reason="this kernel has no vcan (see the no-vcan test)")
def test_real_vcan_create_idempotent_and_down():
    name = f"cdt{uuid.uuid4().hex[:8]}"
    try:
        first = run(name)
        assert (first.returncode, first.stdout) == (0, f"created: {name} (up)\n")
        assert _link_exists(name)
        state = subprocess.run([IP, "-oneline", "link", "show", "dev", name], capture_output=True,
                               text=True, check=True).stdout
        assert ",UP" in state or "<UP" in state or "state UNKNOWN" in state
        again = run(name)
        assert (again.returncode, again.stdout) == (0, f"up: {name} (already existed)\n")
        down = run("--down", name)
        assert (down.returncode, down.stdout) == (0, f"removed: {name}\n")
        assert not _link_exists(name)
        gone = run("--down", name)
        assert (gone.returncode, gone.stdout) == (0, f"absent: {name} (nothing to remove)\n")
    finally:
        if _link_exists(name):
            subprocess.run([IP, "link", "delete", "dev", name], check=False)


def test_script_is_strict_bash_without_eval():
    text = SCRIPT.read_text()
    assert text.startswith("#!/usr/bin/env bash\n")
    assert "set -euo pipefail" in text
    assert not any(line.strip().startswith("eval") or " eval " in line for line in text.splitlines())
    assert os.access(SCRIPT, os.X_OK)
    subprocess.run(["bash", "-n", str(SCRIPT)], check=True)

