"""``candiag plot EVENTLOG|REPLAY.jsonl -o timeline.svg|png``: the paper's
Figure 3 as a picture."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..agent.eventlog import read_events
from ..errors import CandiagError
from ..plot import build_timeline, render


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "plot", help="draw an event log or a replay as a timeline picture",
        description="One row per observer (ok / violated / unknown over time), faults, "
                    "diagnoses and each repair step marked, the recovery time annotated. Reads "
                    "the agent's event log (candiag run --event-log) or candiag replay --json "
                    "output. Needs matplotlib (pip install 'candiag[plot]'). Exit 0 written, "
                    "2 error.")
    parser.add_argument("events", help="event log or replay JSON lines")
    parser.add_argument("-o", "--output", required=True, help="the picture: NAME.svg or NAME.png")
    parser.add_argument("--title", default=None, help="title (default: the input's name)")
    parser.set_defaults(func=_do_plot)


def _do_plot(args: argparse.Namespace) -> int:
    source = Path(args.events)
    if not source.is_file():
        raise CandiagError(f"no such file: {source}")
    timeline = build_timeline(read_events(source))
    render(timeline, args.output, args.title if args.title is not None else source.name)
    print(f"wrote {args.output}: {len(timeline.rows)} observers, {len(timeline.marks)} marks, "
          f"{len(timeline.steps)} repair steps over {timeline.end:.1f} s")
    return 0
