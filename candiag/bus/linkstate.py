"""The CAN controller as the kernel sees it (socketcan): its state, its
error counters and how often it passed through each error state, from

    ip -details -statistics -json link show dev CH

(``linkinfo.info_data.state`` and ``berr_counter``, ``linkinfo.info_xstats``).
A vcan or a missing ``ip`` has none of it: None, never an exception. The
command is an argv list run by an injected ``runner``, never a shell.
"""

from __future__ import annotations

import json
import subprocess
from typing import Any, Callable

Runner = Callable[..., "subprocess.CompletedProcess[str]"]

#: the kernel's counters of error-state changes, in the report's words
XSTATS = ("error_warning", "error_passive", "bus_off", "restarts", "bus_error", "arbitration_lost")


def ip_link(channel: str, runner: Runner = subprocess.run, timeout_s: float = 1.0,
            statistics: bool = False) -> dict[str, Any] | None:
    """The interface's entry of ``ip -details -json link show``; None if it
    cannot be had."""
    argv = ["ip", "-details", *(["-statistics"] if statistics else []), "-json",
            "link", "show", "dev", channel]
    try:
        proc = runner(argv, capture_output=True, text=True, timeout=timeout_s, check=False)
        links = json.loads(proc.stdout) if proc.returncode == 0 else []
        return links[0] if links and isinstance(links[0], dict) else None
    except (OSError, subprocess.SubprocessError, ValueError, TypeError):
        return None


def parse_link_state(link: dict[str, Any] | None) -> dict[str, Any] | None:
    """``{"state": "error-active", "tec": 0, "rec": 0, "counts": {...}}``
    from an ``ip`` link entry; None where it has no CAN controller state."""
    info = (link or {}).get("linkinfo") or {}
    data = info.get("info_data") or {}
    state = data.get("state")
    if not isinstance(state, str):
        return None
    berr = data.get("berr_counter") or {}
    xstats = info.get("info_xstats") or {}
    return {
        "state": state.lower(),
        "tec": berr.get("tx") if isinstance(berr.get("tx"), int) else None,
        "rec": berr.get("rx") if isinstance(berr.get("rx"), int) else None,
        "restart_ms": data.get("restart_ms"),
        "counts": {k: xstats[k] for k in XSTATS if isinstance(xstats.get(k), int)},
    }


def link_state(channel: str, runner: Runner = subprocess.run) -> dict[str, Any] | None:
    """The controller's state as the kernel has it, or None."""
    return parse_link_state(ip_link(channel, runner, statistics=True))
