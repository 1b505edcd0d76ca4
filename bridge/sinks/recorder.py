"""Recording raw frames to a python-can log for later `accelbridge replay`.

CAN sources hand every frame they receive to the recorder as a second Notifier listener, so
the log holds exactly what came off the bus (corrupt frames included). UART sources record each
well-formed decoded frame as the CAN frame it stands for (same identifier and payload, the
`channel` field naming the source); UART bytes that never made a frame are counted, not logged.

Theory of operation:
- **Never overwrite.** Every file the recorder opens gets a new name, `<stem>-<UTC start>-<n><suffix>`
  (n counts the files of one run, and steps on past any name that already exists), so a restart or
  a rotation (by `record.max_bytes` and `record.max_seconds`) starts a new file. Each is logged.
- **Bounded loss on a crash.** The writer is flushed at most FLUSH_S after a frame was written
  (at the next frame, or at the service's next housekeeping tick): text formats to the page cache,
  .blf as a closed log container with its file header rewritten, so that a `kill -9` loses at most
  that much, and python-can's own readers read what is there.
- **A disk that fails does not stop the bridge.** Any OSError while writing (full or read-only
  disk) closes the file, is logged once per kind (errno) and counted; frames are dropped (counted)
  until a retry with capped, jittered backoff opens a new file. Nothing here raises into a Notifier
  thread (which would tear the CAN source down) or into the dispatcher (which would stop the service).
- **A file deleted under it is noticed.** At every flush and housekeeping tick the open files are
  checked for a link count of zero (deleted, or their directory removed): the frames in them are
  counted lost (`frames_lost`, `files_lost`), it is logged, and a new file is opened (its directory
  made again), so `writing: 1` means a file that can still be read.
- **A sidecar beside each file**, `<file>.meta.jsonl`: what an estimate depended on other than the
  frames (the calibrations the pipelines loaded, every fix handed to a filter, refused or not, and
  every host command, with where in the stream it was applied), for `accelbridge replay` (bridge/core/replay.py) to apply in the same place.

Only a path that cannot be written at start is a user error (UsageError, exit 2): check_writable().
"""

from __future__ import annotations

import contextlib
import datetime as dt
import errno
import logging
import os
import pathlib
import threading
import time
from collections import Counter
from collections.abc import Callable
from typing import Any, Final

import can
import orjson

from protocol import Message, encode_can

from ..backoff import Backoff
from ..config import RecordConfig
from ..errors import UsageError
from ..fs import TRANSIENT_ERRNOS, describe, write_problem
from ..sources.asc import AscWriter

log = logging.getLogger("accelbridge.recorder")

#: a frame is on disk (page cache) at most this long after it was recorded
FLUSH_S: Final = 0.2
RETRY_INITIAL_S: Final = 1.0
RETRY_MAX_S: Final = 10.0
META_SUFFIX: Final = ".meta.jsonl"


def sidecar_path(path: pathlib.Path) -> pathlib.Path:
    """The metadata file that goes with a recording."""
    return path.with_name(path.name + META_SUFFIX)


def check_writable(config: RecordConfig) -> None:
    """Raise UsageError (one line, naming the key) when files cannot be created where record.path
    says (missing permission, read-only file system, a file where a directory should be). A full
    disk is not a user error: the recorder counts it and retries."""
    exc = write_problem(config.path.parent)
    if exc is not None and exc.errno not in TRANSIENT_ERRNOS:
        raise UsageError(f"record.path {config.path}: cannot create files in {config.path.parent}: {describe(exc)}")


class _BlfWriter(can.BLFWriter):
    """python-can's BLFWriter with a flush. It buffers up to a 128 kB container and writes its
    header only at stop(), so a killed bridge left an unreadable file; flush_all closes the
    container and rewrites the header (start time, object count) as stop() does, through the
    base class's own methods (python-can has no public flush for BLF: a subclass is the extension
    point it offers; tests/system/test_record_formats.py reads the file after a kill -9)."""

    def flush_all(self) -> None:
        self._flush()
        end = self.file.tell()
        self.file.seek(0)
        self._write_header(end)
        self.file.seek(end)
        self.file.flush()


def _open_writer(path: pathlib.Path) -> Any:
    suffix = path.suffix.lower()
    if suffix == ".asc":
        return AscWriter(str(path))
    if suffix == ".blf":
        return _BlfWriter(str(path))
    return can.Logger(str(path))


def _flush(writer: Any) -> None:
    if isinstance(writer, _BlfWriter):
        writer.flush_all()
    else:
        writer.file.flush()


class Recorder(can.Listener):
    """Thread-safe: Notifier threads of several buses and the event loop write to it."""

    def __init__(self, config: RecordConfig, *, clock: Any = time.monotonic) -> None:
        check_writable(config)
        self.config = config
        self._clock = clock
        self._lock = threading.Lock()
        self._started = dt.datetime.now(dt.UTC).strftime("%Y%m%dT%H%M%S")
        self._index = 0
        self._writer: Any = None
        self._meta: Any = None
        self.path: pathlib.Path | None = None
        self._opened = 0.0
        self._dirty_since: float | None = None
        self._file_frames = 0
        self._retry_at = 0.0
        self._backoff = Backoff(RETRY_INITIAL_S, RETRY_MAX_S)
        self._logged: set[str] = set()
        #: frames, dropped, errors, files, meta_dropped, refused, frames_lost, files_lost
        self.counters: Counter[str] = Counter()
        #: called (under the lock, in any thread) after every new file; the records each returns
        #: go into the new sidecar (the service's: the calibrations in force)
        self.on_open: list[Callable[[], list[dict[str, Any]]]] = []
        try:
            self._open()
        except OSError as exc:
            if exc.errno not in TRANSIENT_ERRNOS:
                raise UsageError(f"record.path {config.path}: cannot write: {exc.strerror}") from None
            self._failed(exc, "the first file at")

    @property
    def frames(self) -> int:
        return self.counters["frames"]

    # --- files ---------------------------------------------------------------------------------

    def _next_path(self) -> pathlib.Path:
        base = self.config.path
        while True:
            path = base.with_name(f"{base.stem}-{self._started}-{self._index:03d}{base.suffix}")
            self._index += 1
            if not path.exists() and not sidecar_path(path).exists():
                return path

    def _open(self) -> None:
        path = self._next_path()
        self.config.path.parent.mkdir(parents=True, exist_ok=True)
        writer = _open_writer(path)
        try:
            meta = sidecar_path(path).open("xb")
        except BaseException:
            with contextlib.suppress(Exception):
                writer.stop()
            with contextlib.suppress(OSError):
                path.unlink()
            raise
        self._writer, self._meta, self.path = writer, meta, path
        self._file_frames = 0
        try:
            meta.write(orjson.dumps({"event": "start", "file": path.name, "t": time.time()}) + b"\n")
            meta.flush()
        except BaseException:
            self._close()
            raise
        self._opened = self._clock()
        self._dirty_since = None
        self.counters["files"] += 1
        log.info("recording to %s", path)
        for hook in self.on_open:
            for record in hook():
                self._write_meta(record)

    def _close(self) -> None:
        writer, meta, path = self._writer, self._meta, self.path
        self._writer = self._meta = None
        for closing in (writer.stop if writer is not None else None, meta.close if meta is not None else None):
            if closing is not None:
                with contextlib.suppress(Exception):
                    closing()
        if path is not None and writer is not None and not self._file_frames:
            # nothing recorded in it (the disk failed at once, or no frame came): not worth a file
            for leftover in (path, sidecar_path(path)):
                with contextlib.suppress(OSError):
                    leftover.unlink()

    def _failed(self, exc: OSError, what: str) -> None:
        """A write failed: close, count, log once per kind, retry later with a new file."""
        self.counters["errors"] += 1
        kind = errno.errorcode.get(exc.errno or 0, type(exc).__name__)
        delay = self._backoff.next_delay()
        self._retry_at = self._clock() + delay
        if kind not in self._logged:
            self._logged.add(kind)
            log.warning("record: cannot write %s %s: %s; dropping frames (counted) and retrying",
                        what, self.path or self.config.path, exc.strerror or exc)  # fmt: skip
        self._close()

    def _ensure_open(self) -> bool:
        if self._writer is not None:
            return True
        if self._clock() < self._retry_at:
            return False
        try:
            self._open()
        except OSError as exc:
            self._failed(exc, "a new file beside")
            return False
        log.info("record: writing again (%d frames dropped so far)", self.counters["dropped"])
        self._backoff.reset()
        return True

    def _write_meta(self, record: dict[str, Any]) -> None:
        if self._meta is None:
            self.counters["meta_dropped"] += 1
            return
        try:
            self._meta.write(orjson.dumps(record, option=orjson.OPT_SERIALIZE_NUMPY) + b"\n")
            self._meta.flush()  # rare lines: each goes to disk at once
        except OSError as exc:
            self.counters["meta_dropped"] += 1
            self._failed(exc, "the sidecar of")

    # --- what sources and the service call -------------------------------------------------------

    def on_message_received(self, msg: can.Message) -> None:
        with self._lock:
            if not self._ensure_open():
                self.counters["dropped"] += 1
                return
            try:
                now = self._clock()
                if self._should_rotate(now):
                    self._close()
                    self._open()
                self._writer.on_message_received(msg)
                self.counters["frames"] += 1
                self._file_frames += 1
                if self._dirty_since is None:
                    self._dirty_since = now
                elif now - self._dirty_since >= FLUSH_S:
                    _flush(self._writer)
                    self._dirty_since = None
                    self._check_linked()
            except OSError as exc:
                self.counters["dropped"] += 1
                self._failed(exc, "to")
            except Exception as exc:  # a frame python-can's writer refuses: that frame only
                self.counters["dropped"] += 1
                self.counters["refused"] += 1
                kind = type(exc).__name__
                if kind not in self._logged:
                    self._logged.add(kind)
                    log.warning("record: a frame not written (%s: %s); counted", kind, exc)

    def _should_rotate(self, now: float) -> bool:
        cfg = self.config
        if cfg.max_seconds > 0 and now - self._opened >= cfg.max_seconds:
            return True
        return cfg.max_bytes > 0 and self._writer.file_size() >= cfg.max_bytes

    def record_message(self, t: float, msg: Message, channel: str) -> None:
        arbitration_id, data = encode_can(msg)
        self.on_message_received(can.Message(timestamp=t, arbitration_id=arbitration_id, data=data,
                                             is_extended_id=False, channel=channel))  # fmt: skip

    def meta(self, record: dict[str, Any]) -> None:
        """One line in the current file's sidecar (a fix, a command, a calibration)."""
        with self._lock:
            if self._ensure_open():
                self._write_meta(record)
            else:
                self.counters["meta_dropped"] += 1

    def tick(self) -> None:
        """The service's housekeeping: flush what waits longer than FLUSH_S, retry a failed disk."""
        with self._lock:
            if not self._ensure_open():
                return
            try:
                if self._dirty_since is not None and self._clock() - self._dirty_since >= FLUSH_S:
                    _flush(self._writer)
                    self._dirty_since = None
                self._check_linked()
            except OSError as exc:
                self._failed(exc, "to")

    def _check_linked(self) -> None:
        """A file whose last name is gone (deleted, its directory removed) takes writes that nobody
        can read: count what was in it, say so, and open a new one (under the lock)."""
        gone = [f for f in (self._writer.file, self._meta) if os.fstat(f.fileno()).st_nlink == 0]
        if not gone:
            return
        lost = self._file_frames if self._writer.file in gone else 0
        self.counters["files_lost"] += 1
        self.counters["frames_lost"] += lost
        log.warning("record: %s was deleted while recording (%d frames in it lost); writing a new file",
                    self.path if self._writer.file in gone else sidecar_path(self.path or self.config.path), lost)  # fmt: skip
        self._close()
        try:
            self._open()
        except OSError as exc:
            self._failed(exc, "a new file beside")

    def stats(self) -> dict[str, Any]:
        return {**self.counters, "writing": int(self._writer is not None)}

    def stop(self) -> None:
        with self._lock:
            self._close()
