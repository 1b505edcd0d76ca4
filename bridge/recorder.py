"""Recording raw frames to a python-can log for later `accelbridge replay`.

CAN sources hand every frame they receive to the recorder as a second Notifier listener, so
the log holds exactly what came off the bus (corrupt frames included). UART sources record each
well-formed decoded frame as the CAN frame it stands for (same identifier and payload, the
`channel` field naming the source); UART bytes that never made a frame are counted, not logged.
Rotation by size (python-can's SizedRotatingLogger) and by age (`record.max_seconds`).
"""

from __future__ import annotations

import threading
import time

import can

from protocol import Message, encode_can

from .config import RecordConfig


class _Rotating(can.SizedRotatingLogger):  # type: ignore[misc]
    def __init__(self, path: str, max_bytes: int, max_seconds: float) -> None:
        super().__init__(base_filename=path, max_bytes=max_bytes)
        self.max_seconds = max_seconds
        self._opened = time.monotonic()

    def should_rollover(self, msg: can.Message) -> bool:
        if self.max_seconds > 0 and time.monotonic() - self._opened >= self.max_seconds:
            return True
        return bool(super().should_rollover(msg))

    def do_rollover(self) -> None:
        super().do_rollover()
        self._opened = time.monotonic()


class Recorder(can.Listener):  # type: ignore[misc]
    """Thread-safe: Notifier threads of several buses and the event loop write to it."""

    def __init__(self, config: RecordConfig) -> None:
        config.path.parent.mkdir(parents=True, exist_ok=True)
        self._logger = _Rotating(str(config.path), config.max_bytes, config.max_seconds)
        self._lock = threading.Lock()
        self.frames = 0

    def on_message_received(self, msg: can.Message) -> None:
        with self._lock:
            self._logger.on_message_received(msg)
            self.frames += 1

    def record_message(self, t: float, msg: Message, channel: str) -> None:
        arbitration_id, data = encode_can(msg)
        self.on_message_received(can.Message(timestamp=t, arbitration_id=arbitration_id, data=data,
                                             is_extended_id=False, channel=channel))  # fmt: skip

    def stop(self) -> None:
        with self._lock:
            self._logger.stop()
