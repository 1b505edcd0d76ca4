"""Where frames come from: python-can buses, UART ports, and recorded logs.

    base      Source: one long-running run() per link, decoded events into the service's buffer,
              reopened with backoff (the theory of operation is there)
    can       CanSource: any python-can interface, read by python-can's Notifier thread
    socketcand_loop  SocketcandSource: `interface = "socketcand"` read on the event loop (the default)
    slcan_loop  SlcanSource: `interface = "slcan"` on a serial device, read on the event loop (the default)
    uart      UartSource: a serial port or a socket:// URL, COBS + CRC framing
    logfiles  recorded CAN logs and UART captures, read for replay and decode

SOURCE_TYPES maps a config `type` to its class's module, imported when a source of that type is
made (a UART-only bridge never imports python-can's source code).
"""

from __future__ import annotations

import importlib
from typing import Final

from ..buffer import DropOldest
from ..config import SourceConfig
from .base import Item, Source

#: config `type` -> (module, class)
SOURCE_TYPES: Final[dict[str, tuple[str, str]]] = {"can": ("can", "CanSource"), "uart": ("uart", "UartSource")}


def source_class(kind: str) -> type[Source]:
    module, name = SOURCE_TYPES[kind]
    cls: type[Source] = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    return cls


def make_source(config: SourceConfig, out: DropOldest[Item]) -> Source:
    if config.type == "can" and config.interface == "socketcand" and dict(config.options).get("reader") != "notifier":
        from .socketcand_loop import SocketcandSource

        return SocketcandSource(config, out)
    if (
        config.type == "can"
        and config.interface == "slcan"
        and dict(config.options).get("reader") != "notifier"
        and "://" not in (config.channel or "")  # a pyserial URL has no file descriptor to watch
    ):
        from .slcan_loop import SlcanSource

        return SlcanSource(config, out)
    return source_class(config.type)(config, out)


__all__ = ["SOURCE_TYPES", "Item", "Source", "make_source", "source_class"]
