"""Where candiag keeps its files, and whether a path is safe for an agent
that runs as root to write.

Defaults: the state (event log, service logs) in ``/var/lib/candiag/`` as
root, ``$XDG_STATE_HOME/candiag/`` (``~/.local/state/candiag/``) otherwise;
the control sockets in ``/run`` as root, ``$XDG_RUNTIME_DIR`` otherwise,
and without it in a private directory ``TMPDIR/candiag-UID/`` (0700).

A path is safe (:func:`unsafe_reason` says why not) when no other user can
swap anything on the way to it: each directory on it is owned by the
agent's user or root and is not writable by group or others, unless it has
the sticky bit (``/tmp``: there nobody may rename or remove another's
entry), and no symbolic link on it belongs to another user. Files are then
opened with ``O_NOFOLLOW`` (:func:`open_append`), so a link planted at the
file itself is refused too.
"""

from __future__ import annotations

import os
import stat
import tempfile
from pathlib import Path

from .errors import CandiagError

#: a directory candiag makes for itself: owner and group may read it
STATE_DIR_MODE = 0o750
PRIVATE_DIR_MODE = 0o700


def trusted_uids() -> frozenset[int]:
    """Whose files and directories the agent may rely on: its own and root's."""
    return frozenset({0, os.geteuid()})


def state_dir() -> Path:
    """The default home of the event log and the service logs."""
    if os.geteuid() == 0:
        return Path("/var/lib/candiag")
    base = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(base) / "candiag"


def runtime_dir() -> Path:
    """The default directory of the control sockets (see the module's
    docstring); :func:`private_dir` makes the fallback when it is used."""
    if os.environ.get("XDG_RUNTIME_DIR"):
        return Path(os.environ["XDG_RUNTIME_DIR"])
    if os.geteuid() == 0:
        return Path("/run")
    return private_runtime_dir()


def private_runtime_dir() -> Path:
    """``TMPDIR/candiag-UID``: the sockets' directory where there is no
    other (and the demo's control socket's); made by :func:`private_dir`."""
    return Path(tempfile.gettempdir()) / f"candiag-{os.geteuid()}"


def private_dir(path: Path) -> Path:
    """``path`` as a directory only this user can enter: made 0700 if
    missing; refused (:class:`CandiagError`) if it is a link, another's, or
    open to group or others."""
    try:
        os.mkdir(path, PRIVATE_DIR_MODE)
    except FileExistsError:
        pass
    except OSError as exc:
        raise CandiagError(f"cannot make the private directory {path}: {exc.strerror}") from exc
    st = os.lstat(path)
    if not stat.S_ISDIR(st.st_mode):
        raise CandiagError(f"{path} should be a private directory but is not a directory")
    if st.st_uid != os.geteuid() or st.st_mode & 0o077:
        raise CandiagError(f"{path} should be a private directory (mode 0700, owner uid "
                           f"{os.geteuid()}) but has mode {stat.S_IMODE(st.st_mode):04o}, owner uid "
                           f"{st.st_uid}")
    return path


def unsafe_reason(path: str | Path, *, directory: bool = False,
                  follow: bool = False) -> str | None:
    """Why another user could swap ``path`` or a directory on the way to it
    (None: nobody can). Parts that do not exist yet are not looked at (the
    agent makes them itself); ``path`` itself must not be a link (with
    ``follow``: none of another user's), and is looked at as a directory
    only with ``directory``."""
    trusted = trusted_uids()
    lexical = Path(os.path.abspath(path))
    for chain in (lexical, Path(os.path.realpath(lexical))):
        for part in (*reversed(chain.parents), chain):
            try:
                st = os.lstat(part)
            except (FileNotFoundError, NotADirectoryError):
                break  # made later, or an open that fails as it would anyway
            except OSError as exc:
                return f"{part} cannot be looked at: {exc.strerror}"
            if stat.S_ISLNK(st.st_mode):
                if part == chain and not follow:
                    return f"{part} is a symbolic link"
                if st.st_uid not in trusted:
                    return f"{part} is a symbolic link owned by uid {st.st_uid}"
            elif stat.S_ISDIR(st.st_mode) and (part != chain or directory):
                reason = _directory_reason(part, st, trusted)
                if reason:
                    return reason
    return None


def _directory_reason(part: Path, st: os.stat_result, trusted: frozenset[int]) -> str | None:
    mode = stat.S_IMODE(st.st_mode)
    if st.st_uid not in trusted:
        return f"directory {part} is owned by uid {st.st_uid} (mode {mode:04o})"
    if mode & 0o022 and not mode & stat.S_ISVTX:
        return f"directory {part} is writable by others without the sticky bit (mode {mode:04o})"
    return None


def check_path(path: str | Path, what: str, *, directory: bool = False) -> Path:
    """``path`` if :func:`unsafe_reason` finds nothing, else a
    :class:`CandiagError` naming ``what`` (``event log``, ``log directory``)."""
    reason = unsafe_reason(path, directory=directory)
    if reason is not None:
        raise CandiagError(f"refusing the {what} {path}: {reason}")
    return Path(path)


def make_dirs(path: str | Path, mode: int = STATE_DIR_MODE) -> None:
    """``mkdir -p`` with ``mode`` for what it makes."""
    Path(path).mkdir(mode=mode, parents=True, exist_ok=True)


def open_append(path: str | Path, mode: int = 0o640, *, read: bool = False) -> int:
    """A file descriptor appending to ``path`` (made with ``mode``), never
    through a symbolic link (``OSError`` ELOOP)."""
    flags = (os.O_RDWR if read else os.O_WRONLY) | os.O_APPEND | os.O_CREAT | os.O_CLOEXEC \
        | os.O_NOFOLLOW
    return os.open(path, flags, mode)
