"""A command on a small file system of its own, for the full-disk tests.

Run as (:func:`wrap` builds this argv; :func:`unavailable` says why it
cannot run here)::

    unshare --mount --propagation private -- \\
        python tests/fullfs_helper.py DIR SIZE -- CMD ARGS...

It mounts a tmpfs of SIZE (``mount -o size=``) on DIR in a private mount
namespace, so that nobody outside sees it, and execs CMD there. Another
process reaches the file system with :func:`inside` (``nsenter --mount``
into CMD's namespace); it is gone with the last process of the namespace.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: fills the file system given as argv[1] with argv[1]/fill until it is full
FILL_PY = """\
import errno, os, sys
with open(os.path.join(sys.argv[1], "fill"), "ab", buffering=0) as f:
    try:
        while True:
            f.write(b"x" * 4096)
    except OSError as exc:
        assert exc.errno == errno.ENOSPC, exc
"""


def unavailable() -> str | None:
    """Why a private tmpfs cannot be mounted here, or None."""
    if os.geteuid() != 0:
        return "mounting a small tmpfs in a private mount namespace needs root"
    for tool in ("unshare", "nsenter", "mount"):
        if shutil.which(tool) is None:
            return f"the {tool} command is missing"
    probe = subprocess.run(["unshare", "--mount", "--propagation", "private", "--",
                            "mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", "/mnt"],
                           capture_output=True, text=True, timeout=30)
    if probe.returncode != 0:
        return f"unshare --mount with a tmpfs failed: {probe.stderr.strip()}"
    return None


def wrap(directory: os.PathLike[str] | str, size: str, cmd: list[str]) -> list[str]:
    """``cmd`` with a tmpfs of ``size`` on ``directory`` (private to it)."""
    return ["unshare", "--mount", "--propagation", "private", "--", sys.executable,
            str(Path(__file__).resolve()), str(directory), size, "--", *cmd]


def inside(pid: int, cmd: list[str], **kwargs) -> subprocess.CompletedProcess:
    """``cmd`` run in the mount namespace of process ``pid``."""
    kwargs.setdefault("timeout", 30)
    return subprocess.run(["nsenter", "--target", str(pid), "--mount", "--", *cmd],
                          capture_output=True, text=True, **kwargs)


def fill(pid: int, directory: os.PathLike[str] | str) -> None:
    """Fill the file system on ``directory`` (as process ``pid`` sees it)."""
    proc = inside(pid, [sys.executable, "-c", FILL_PY, str(directory)])
    assert proc.returncode == 0, proc.stderr


def free(pid: int, directory: os.PathLike[str] | str) -> None:
    proc = inside(pid, ["rm", "-f", str(Path(directory) / "fill")])
    assert proc.returncode == 0, proc.stderr


def main(argv: list[str]) -> int:
    if len(argv) < 4 or argv[2] != "--":
        print("usage: fullfs_helper.py DIR SIZE -- CMD ARGS...", file=sys.stderr)
        return 2
    directory, size, cmd = argv[0], argv[1], argv[3:]
    subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size},mode=0755", "tmpfs", directory],
                   check=True)
    os.execvp(cmd[0], cmd)
    return 127


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
