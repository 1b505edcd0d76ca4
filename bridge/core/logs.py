"""Logging set-up shared by the commands: one handler on stderr, text or JSON lines, and the
third-party loggers that are too loud turned down."""

from __future__ import annotations

import json
import logging
import sys

from ..config import Config


class _JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        out = {"t": round(record.created, 3), "level": record.levelname.lower(), "logger": record.name,
               "msg": record.getMessage()}  # fmt: skip
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info)
        return json.dumps(out)


def setup_logging(cfg: Config) -> None:
    handler = logging.StreamHandler(sys.stderr)
    if cfg.log_format == "json":
        handler.setFormatter(_JsonFormatter())
    else:
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(cfg.log_level.upper())
    quiet()


def quiet() -> None:
    # python-can's socketcand client warns on every partial TCP read ("Got incomplete message")
    logging.getLogger("can.interfaces.socketcand.socketcand").setLevel(logging.ERROR)
    logging.getLogger("can.interfaces.socketcand").setLevel(logging.ERROR)
