"""A full or read-only disk under the state directory or the recording: failures
are counted and retried, and estimation and publishing go on at the full rate.

The disk is a real one: a 256 kB tmpfs mounted for the test (root only; skipped elsewhere), filled
to ENOSPC with a file or remounted read-only. "Full rate" is checked without timing: with
publish_rate_hz above the sample rate every sample is published, so the subscriber's sequence
numbers must run without a gap while the disk is failing."""

from __future__ import annotations

import asyncio
import contextlib
import errno
import itertools
import json
import pathlib
import signal
import subprocess
from collections.abc import Callable, Iterator
from typing import Any

import can
import pytest

from tests.support import (
    Collector,
    PrivateBroker,
    Proc,
    bridge_config,
    bridge_run,
    socketcand_source,
    uart_source,
    unavailable,
)

NODE = 9
RUN_OF = 300  # consecutive samples published while the disk fails
DEADLINE_S = 40.0


@contextlib.contextmanager
def small_disk(path: pathlib.Path, size: str = "256k") -> Iterator[pathlib.Path]:
    path.mkdir(parents=True)
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True)
    if mounted.returncode != 0:
        unavailable(f"cannot mount a tmpfs here: {mounted.stderr.decode().strip()}")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


def fill(disk: pathlib.Path) -> pathlib.Path:
    """Fill the disk to ENOSPC; the file returned frees it again."""
    filler = disk / "filler"
    with filler.open("wb", buffering=0) as fh:
        for chunk in (65536, 4096, 512, 1):
            with contextlib.suppress(OSError):
                while True:
                    fh.write(b"\0" * chunk)
    with pytest.raises(OSError) as full, (disk / "probe").open("wb") as probe:
        probe.write(b"x" * 4096)
        probe.flush()
    assert full.value.errno == errno.ENOSPC
    return filler


def stats(collector: Collector) -> list[dict[str, Any]]:
    return [json.loads(p) for p in collector.topic("accelbridge/bridge/stats")]


def longest_run(seqs: list[int]) -> int:
    best = run = 1 if seqs else 0
    for a, b in itertools.pairwise(seqs):
        run = run + 1 if b == a + 1 else 1
        best = max(best, run)
    return best


async def until(what: str, check: Callable[[], bool], bridge: Proc, timeout: float = DEADLINE_S) -> None:
    async with asyncio.timeout(timeout):
        while not check():
            assert bridge.proc.poll() is None, f"the bridge exited ({bridge.proc.returncode}) waiting for {what}"
            await asyncio.sleep(0.1)


def _sim(tmp: pathlib.Path, link: str) -> tuple[Proc, str]:
    transport = "uart-tcp" if link == "uart" else "socketcand"
    sim = Proc("sim", "--transport", transport, "--wait-client", "--node", str(NODE), "--realtime", "--duration", "60",
               stderr=tmp / "sim.err")  # fmt: skip
    ready = sim.event("ready")
    source = uart_source(ready["url"]) if link == "uart" else socketcand_source(ready["port"], ready["channel"])
    return sim, source


async def _session(tmp: pathlib.Path, broker: PrivateBroker, link: str, tables: str, bridge_dir: str,
                   body: Callable[[Collector, Proc], Any]) -> Collector:  # fmt: skip
    sim, source = _sim(tmp, link)
    try:
        cfg = bridge_config(tmp / "bridge.toml", broker.url, source, tables=tables,
                            mqtt="state_interval_s = 0.5\npublish_rate_hz = 1000.0\n")  # fmt: skip
        cfg.write_text(cfg.read_text().replace('state_dir = "state"', f'state_dir = "{bridge_dir}"'))
        async with bridge_run(cfg, broker.port, tmp / "bridge.err") as (bridge, collector):
            await body(collector, bridge)
            assert bridge.stop(signal.SIGINT) == 0, (tmp / "bridge.err").read_text()[-2000:]
    finally:
        sim.stop()
    return collector


def _seqs_after(collector: Collector, index: int) -> list[int]:
    return [json.loads(p)["seq"] for t, p, _ in collector.messages[index:] if t == f"accelbridge/{NODE}/position"]


@pytest.mark.parametrize("failure", ["full", "read-only"])
async def test_state_dir_failure_never_stops_estimation(tmp_path: pathlib.Path, broker: PrivateBroker,
                                                        failure: str) -> None:  # fmt: skip
    with small_disk(tmp_path / "disk") as disk:
        state = disk / "state"
        state.mkdir()
        filler = fill(disk) if failure == "full" else None
        if failure == "read-only":
            subprocess.run(["mount", "-o", "remount,ro", str(disk)], check=True)

        async def body(collector: Collector, bridge: Proc) -> None:
            await until("estimates", lambda: longest_run(_seqs_after(collector, 0)) >= RUN_OF, bridge)

            def failing() -> bool:  # (the first save is at the end of the 1 s calibration, before any estimate)
                return any(s.get("persist", {}).get("errors", 0) >= 1 for s in stats(collector))

            await until("a failed save, counted", failing, bridge)
            if filler is not None:  # space again: the pending calibration is saved by a retry
                filler.unlink()
                await until("the retried save", lambda: stats(collector)[-1]["persist"]["pending"] == 0, bridge)
                assert (state / f"node-{NODE}.rest.json").exists()

        await _session(tmp_path, broker, "uart", "", str(state), body)
    log = (tmp_path / "bridge.err").read_text()
    assert log.count("cannot save") == 1, log  # logged once, counted after


FORMATS = [".log", ".asc", ".blf", ".csv"]


@pytest.mark.parametrize("link", ["uart", "can"])
@pytest.mark.parametrize("suffix", FORMATS)
async def test_recording_onto_a_full_disk(tmp_path: pathlib.Path, broker: PrivateBroker, link: str,
                                          suffix: str) -> None:  # fmt: skip
    with small_disk(tmp_path / "disk") as disk:
        filler = fill(disk)

        async def body(collector: Collector, bridge: Proc) -> None:
            await until("estimates", lambda: longest_run(_seqs_after(collector, 0)) >= RUN_OF, bridge)

            def dropping() -> bool:  # the disk was full all along
                return any((s.get("record") or {}).get("dropped", 0) >= RUN_OF for s in stats(collector))

            await until("dropped frames, counted", dropping, bridge)
            assert all(s["sources"][next(iter(s["sources"]))]["connects"] == 1 for s in stats(collector)[-1:])
            filler.unlink()  # space again: the recorder opens a new file and records

            def recording() -> bool:
                last = stats(collector)[-1]["record"]
                return bool(last["writing"]) and last["frames"] >= 100

            await until("recording again", recording, bridge)

        await _session(tmp_path, broker, link, f'[record]\npath = "{disk}/rec/bridge{suffix}"\n', "state", body)
        frames = 0
        for path in sorted((disk / "rec").glob(f"*{suffix}")):
            with contextlib.suppress(Exception):  # the files cut short by the full disk
                reader = (
                    can.ASCReader(str(path), relative_timestamp=False) if suffix == ".asc" else can.LogReader(str(path))
                )
                for _ in reader:
                    frames += 1
        assert frames >= 100
    log = (tmp_path / "bridge.err").read_text()
    assert log.count("record: cannot write") <= 2, log  # once per kind (ENOSPC), not per frame


async def test_unwritable_record_path_is_a_usage_error(tmp_path: pathlib.Path) -> None:
    with small_disk(tmp_path / "disk") as disk:
        subprocess.run(["mount", "-o", "remount,ro", str(disk)], check=True)
        cfg = bridge_config(tmp_path / "bridge.toml", "mqtt://127.0.0.1:1", uart_source("socket://127.0.0.1:1"),
                            tables=f'[record]\npath = "{disk}/rec/bridge.log"\n')  # fmt: skip
        from tests.support import cli

        result = await asyncio.to_thread(cli, "run", "--config", str(cfg), "--duration", "5")
    assert result.returncode == 2, result.stderr
    assert "Traceback" not in result.stderr
    assert result.stderr.strip().splitlines()[-1].startswith("accelbridge run: error: record.path")
