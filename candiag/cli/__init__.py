"""The ``candiag`` command line. One module per subcommand, each with
``add_subparser(subparsers)`` and a ``_do_<cmd>(args)`` that returns the exit
status.

Exit status (all subcommands): 0 healthy / no fault / success, 1 faults
found, 2 usage error, broken model or other error (an unexpected one too:
one ``error:`` line, the traceback with ``--debug``).
"""

from __future__ import annotations

import argparse
import logging
import sys
import traceback
from typing import Sequence

from .. import __version__
from ..errors import CandiagError, ModelError
from . import agent, demo, diagnose, emulate, inject, model, replay

EXIT_OK, EXIT_FAULT, EXIT_ERROR = 0, 1, 2

#: subcommand modules, in the order ``--help`` lists them
SUBCOMMANDS = (model, diagnose, replay, agent, demo, inject, emulate)


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # usage errors exit 2 (argparse does too)
        self.print_usage(sys.stderr)
        self.exit(EXIT_ERROR, f"error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="candiag", description="Runtime diagnosis and repair of robot "
                     "control software on CAN.")
    parser.add_argument("--version", action="version", version=f"candiag {__version__}")
    parser.add_argument("--debug", action="store_true", help="log debug lines and show tracebacks")
    parser.add_argument("-v", "--verbose", action="store_true", help="log info lines")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    subparsers.required = True
    for module in SUBCOMMANDS:
        module.add_subparser(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.DEBUG if args.debug else logging.INFO if args.verbose else logging.WARNING
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return args.func(args)
    except ModelError as exc:
        for line in exc.problems:
            print(line, file=sys.stderr)
        print(f"error: broken model ({len(exc.problems)} problem"
              f"{'s' if len(exc.problems) != 1 else ''})", file=sys.stderr)
        return EXIT_ERROR
    except CandiagError as exc:
        if args.debug:
            traceback.print_exc()
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        return EXIT_OK
    except Exception as exc:  # a bug or an OS error nobody translated: never "faults found"
        if args.debug:
            traceback.print_exc()
        detail = str(exc).splitlines()[0] if str(exc) else ""
        print(f"error: unexpected {type(exc).__name__}{': ' + detail if detail else ''} in "
              f"candiag {args.command}" + ("" if args.debug else " (--debug shows the traceback)"),
              file=sys.stderr)
        return EXIT_ERROR


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
