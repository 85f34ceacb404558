"""``python3 -m candiag.robot SERVICE``: run one service of the emulated robot.

Environment: ``CANDIAG_MQTT_HOST`` (default 127.0.0.1), ``CANDIAG_MQTT_PORT``
(1883), ``CANDIAG_CAN_INTERFACE`` / ``CANDIAG_CAN_CHANNEL`` (the CAN service
only; default ``virtual`` / ``robot``), ``CANDIAG_LOG_LEVEL`` (INFO).
Logs go to stderr. Exit status: 0 stopped by SIGINT/SIGTERM, 1 stuck
workers ended by SIGTERM (or ``crash`` with ``{"code": 1}``), 2 usage error
or a service that cannot start; killed by SIGKILL after ``crash``.
"""

from __future__ import annotations

import logging
import os
import sys

from . import SERVICES, service_class
from .base import ServiceError, broker_from_env

USAGE = f"usage: python3 -m candiag.robot SERVICE   (SERVICE: {', '.join(SERVICES)})"


def main(argv: list[str]) -> int:
    if len(argv) != 1 or argv[0] not in SERVICES:
        print(USAGE, file=sys.stderr)
        return 2
    level = os.environ.get("CANDIAG_LOG_LEVEL", "INFO").upper()
    logging.basicConfig(level=getattr(logging, level, logging.INFO), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        host, port = broker_from_env()
        service = service_class(argv[0])(host, port)
        return int(service.run())
    except ServiceError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
