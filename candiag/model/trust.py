"""Whether a model may be trusted with the agent's user: its ``run``,
``safe_state`` and ``env`` run as that user (root on a robot), so whoever
can write the model, or an EDS file it names, is that user.

As sshd's ``StrictModes``: the file must be owned by the agent's user or
root and not be writable by group or others, and so must every directory
on the way to it (a directory with the sticky bit, as ``/tmp``, may be
writable by others: nobody may rename another's entry there); a symbolic
link on the way must belong to the agent's user or root too.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

from ..errors import CandiagError
from ..paths import trusted_uids, unsafe_reason
from .types import Kind, Model


def untrusted_file(path: str | Path) -> str | None:
    """Why another user could change the file ``path`` (None: nobody can)."""
    reason = unsafe_reason(path, follow=True)
    if reason is not None:
        return reason
    try:
        st = os.stat(path)
    except OSError as exc:
        return f"{path} cannot be looked at: {exc.strerror}"
    mode = stat.S_IMODE(st.st_mode)
    if st.st_uid not in trusted_uids():
        return f"{path} is owned by uid {st.st_uid} (mode {mode:04o})"
    if mode & 0o022:
        return f"{path} is writable by others (mode {mode:04o})"
    return None


def check_model_trust(path: str | Path, model: Model | None = None) -> None:
    """Raise :class:`CandiagError`, a line per file, if another user than
    the agent's or root could change the model file ``path`` or an EDS
    file of ``model``."""
    files = [Path(path)]
    if model is not None:
        files += [Path(str(c.params["eds"])) for c in model.components.values()
                  if c.kind is Kind.CANOPEN_NODE and c.params.get("eds")]
    problems = [reason for reason in map(untrusted_file, files) if reason is not None]
    if problems:
        raise CandiagError(
            f"refusing the model {path}: its commands would run as uid {os.geteuid()}, but "
            + "; ".join(problems) + " (chmod go-w or chown it; --trust-model for development)")
