"""The paper's Figure 3 as a picture (``candiag plot``, ``candiag demo
--plot``): one row per observer (ok / violated / unknown over time), the
faults, diagnoses and repair steps marked, each recovery time annotated.

:func:`build_timeline` is pure (records of an event log or of ``candiag
replay --json`` in, a :class:`Timeline` out); :func:`render` draws it with
matplotlib (the optional ``plot`` extra), without pyplot's global state.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

from .errors import CandiagError

STATES = ("ok", "violated", "unknown")
COLOURS = {"ok": "#2ca02c", "violated": "#d62728", "unknown": "#c7c7c7"}
FORMATS = (".svg", ".png")
#: the row of the repair steps, under the observers
REPAIR_ROW = "repair"


@dataclass(frozen=True)
class Mark:
    t: float
    kind: str  # fault, diagnosis, repaired, repair failed, recovered, not recovered, gave up
    text: str


@dataclass
class Timeline:
    """Times in seconds from ``t0`` (the first record)."""

    t0: float
    end: float = 0.0
    #: observer -> [(start, end, state)], in the order the observers first appear
    rows: dict[str, list[tuple[float, float, str]]] = field(default_factory=dict)
    marks: list[Mark] = field(default_factory=list)
    #: repair steps: (start, end, "action component", ok)
    steps: list[tuple[float, float, str, bool]] = field(default_factory=list)
    #: (fault or first violation, recovered, recover_ms)
    recoveries: list[tuple[float, float, float]] = field(default_factory=list)


def _at(record: dict) -> float:
    at = record.get("at")
    return float(at) if isinstance(at, (int, float)) else float(record["t"])


def build_timeline(records: Iterable[dict]) -> Timeline:
    """The records (each with ``t`` and ``event``), in time order."""
    records = sorted((r for r in records if isinstance(r.get("t"), (int, float))
                      and isinstance(r.get("event"), str)), key=lambda r: r["t"])
    if not records:
        raise CandiagError("no events to plot (records with 't' and 'event')")
    t0 = min(min(_at(r), r["t"]) for r in records)
    tl = Timeline(t0=t0)
    current: dict[str, tuple[float, str]] = {}  # observer -> (since, state)

    def change(observer: str, at: float, state: str) -> None:
        since, old = current.get(observer, (0.0, "unknown"))
        tl.rows.setdefault(observer, [])
        if at > since:
            tl.rows[observer].append((since, at, old))
        current[observer] = (max(at, since), state)

    first_violation: float | None = None
    fault_at: float | None = None
    plan_at: float | None = None
    for r in records:
        kind, t = r["event"], r["t"] - t0
        if kind in STATES and isinstance(r.get("observer"), str):
            at = _at(r) - t0
            if kind == "violated" and first_violation is None:
                first_violation = at
            change(r["observer"], at, kind)
        elif kind == "fault injected":
            tl.marks.append(Mark(t, "fault", f"fault: {r.get('fault', '?')}"))
            fault_at = t
        elif kind == "diagnosis":
            comps = r.get("components") or []
            text = ", ".join(f"AB({c})" for c in comps) if comps else "all services work properly"
            tl.marks.append(Mark(t, "diagnosis", text))
        elif kind == "plan" and not r.get("dry_run"):
            plan_at = t
        elif kind == "step":
            start = plan_at if plan_at is not None else t
            took = float(r.get("duration_ms") or 0.0) / 1e3
            tl.steps.append((start, start + took, f"{r.get('action', '?')} {r.get('component', '?')}",
                             bool(r.get("ok"))))
            plan_at = start + took
        elif kind in ("repaired", "repair failed"):
            tl.marks.append(Mark(t, kind, kind))
            plan_at = None
            for observer in list(current):  # the agent resets every observer after a repair
                change(observer, t, "unknown")
        elif kind == "recovered":
            # from the fault where it is known (the demo's), else from the
            # first violation as the agent measures it
            recover_ms = r.get("recover_ms")
            if fault_at is not None:
                start = fault_at
            elif isinstance(recover_ms, (int, float)):
                start = t - float(recover_ms) / 1e3
            else:
                start = first_violation if first_violation is not None else t
            tl.recoveries.append((start, t, (t - start) * 1e3))
            fault_at = None
            tl.marks.append(Mark(t, "recovered", "recovered"))
            first_violation = None
        elif kind in ("not recovered", "gave up", "permanent fault"):
            tl.marks.append(Mark(t, kind, f"{kind}: {', '.join(r.get('components') or [r.get('component', '')])}"))
        tl.end = max(tl.end, t, _at(r) - t0 if kind in STATES else t)
    last = max(tl.end, *(s[1] for s in tl.steps), 0.0)
    tl.end = last + max(0.05, 0.1 * last)  # room for the last mark's label
    for observer, (since, state) in current.items():
        tl.rows[observer].append((since, tl.end, state))
    return tl


def render(tl: Timeline, path: str | Path, title: str = "") -> Any:
    """Draw the timeline to ``path`` (.svg or .png); returns the Figure.
    SVG keeps its text as text (searchable, and what the tests read)."""
    path = Path(path)
    if path.suffix.lower() not in FORMATS:
        raise CandiagError(f"the picture's name must end in {' or '.join(FORMATS)}, got {path.name}")
    try:
        import matplotlib
        from matplotlib.figure import Figure
        from matplotlib.patches import Patch
    except ImportError as exc:
        raise CandiagError("candiag plot needs matplotlib: pip install 'candiag[plot]'") from exc
    matplotlib.rcParams["svg.fonttype"] = "none"
    rows = list(tl.rows) + ([REPAIR_ROW] if tl.steps else [])
    fig = Figure(figsize=(12, 1.2 + 0.32 * len(rows)), layout="constrained")
    ax = fig.add_subplot()
    for y, observer in enumerate(rows[:len(tl.rows)]):
        for start, end, state in tl.rows[observer]:
            ax.broken_barh([(start, end - start)], (y - 0.35, 0.7), facecolors=COLOURS[state],
                           gid=f"state-{observer}-{state}")
    if tl.steps:
        y = len(rows) - 1
        for start, end, text, ok in tl.steps:
            ax.broken_barh([(start, max(end - start, 0.005))], (y - 0.35, 0.7),
                           facecolors="#1f77b4" if ok else "#000000", gid="step")
            ax.annotate(text, (start, y + 0.4), fontsize=6, rotation=30, va="bottom")
    styles = {"fault": ("#d62728", "-"), "diagnosis": ("#9467bd", "--"),
              "repaired": ("#1f77b4", ":"), "repair failed": ("#000000", ":"),
              "recovered": ("#2ca02c", "--")}
    for i, mark in enumerate(tl.marks):  # the labels above the rows, on two staggered lines
        colour, line = styles.get(mark.kind, ("#7f7f7f", "-."))
        ax.axvline(mark.t, color=colour, linestyle=line, linewidth=1, gid=f"mark-{mark.kind}")
        ax.annotate(mark.text, (mark.t, -0.75 - 0.6 * (i % 2)), fontsize=7, color=colour,
                    va="center", ha="left", annotation_clip=False,
                    bbox={"facecolor": "white", "edgecolor": "none", "pad": 0.5})
    for start, end, recover_ms in tl.recoveries:
        ax.annotate("", xy=(end, len(rows) + 0.05), xytext=(start, len(rows) + 0.05),
                    arrowprops={"arrowstyle": "<->", "color": "#2ca02c"}, annotation_clip=False)
        ax.annotate(f"recovered in {recover_ms:.0f} ms", ((start + end) / 2, len(rows) - 0.05),
                    ha="center", va="bottom", fontsize=8, color="#2ca02c", annotation_clip=False)
    ax.set_yticks(range(len(rows)), rows, fontsize=7)
    ax.set_ylim(len(rows) + 0.4, -1.7)
    ax.set_xlim(0, tl.end)
    ax.set_xlabel("time (s)")
    ax.grid(axis="x", linewidth=0.3)
    ax.legend(handles=[Patch(color=COLOURS[s], label=s) for s in STATES], loc="upper left",
              bbox_to_anchor=(1.0, 1.0), fontsize=7)
    if title:
        ax.set_title(title, fontsize=9)
    fig.savefig(path)
    return fig
