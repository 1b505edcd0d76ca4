"""Recording, every format: a recording replays to the live estimates
(calibration and fixes included, through the sidecar), a restart never overwrites, a `kill -9`
loses at most the flush bound, and .asc keeps absolute times."""

from __future__ import annotations

import asyncio
import hashlib
import json
import pathlib
import signal
import time
from typing import Any

import aiomqtt
import can
import numpy as np
import pytest

from bridge.pipeline.calibration import Calibration, CalibrationStore
from tests.support import Collector, PrivateBroker, Proc, bridge_config, bridge_run, cli, uart_source

NODE = 31
LOSS_BOUND_S = 1.0  # bridge/sinks/recorder.py FLUSH_S (0.2 s) plus a housekeeping tick (0.5 s), with margin


def _sim(tmp: pathlib.Path, duration: float, name: str = "sim") -> tuple[Proc, dict[str, Any]]:
    sim = Proc("sim", "--transport", "uart-tcp", "--wait-client", "--node", str(NODE), "--realtime",
               "--duration", str(duration), "--scenario", "stop_and_go", stderr=tmp / f"{name}.err")  # fmt: skip
    return sim, sim.event("ready")


def _config(tmp: pathlib.Path, broker: PrivateBroker, url: str, suffix: str, extra: str = "") -> pathlib.Path:
    return bridge_config(tmp / "bridge.toml", broker.url, uart_source(url),
                         tables=f'[record]\npath = "rec/bridge{suffix}"\n{extra}')  # fmt: skip


async def _until(check: Any, bridge: Proc, timeout: float = 30.0) -> None:
    async with asyncio.timeout(timeout):
        while not check():
            assert bridge.proc.poll() is None, "the bridge exited"
            await asyncio.sleep(0.05)


def _positions(collector: Collector) -> list[dict[str, Any]]:
    return [json.loads(p) for t, p, _ in collector.messages if t == f"accelbridge/{NODE}/position"]


async def _live(tmp: pathlib.Path, broker: PrivateBroker, suffix: str, *, count: int = 400, extra: str = "",
                fix_after: int | None = None) -> list[dict[str, Any]]:  # fmt: skip
    """A live run recording `suffix`; the first `count` published estimates (a fix sent after `fix_after`)."""
    sim, ready = _sim(tmp, 30)
    try:
        cfg = _config(tmp, broker, ready["url"], suffix, extra)
        async with bridge_run(cfg, broker.port, tmp / "bridge.err") as (bridge, collector):
            if fix_after is not None:
                await _until(lambda: len(_positions(collector)) >= fix_after, bridge)
                async with aiomqtt.Client("127.0.0.1", broker.port) as client:
                    # near where the node is, so that it passes the innovation gate
                    here = _positions(collector)[-1]["position"]
                    fix = {"position": [here[0] + 0.02, here[1] - 0.01, here[2] + 0.005], "sd": 0.05}
                    await client.publish(f"accelbridge/{NODE}/fix", json.dumps(fix), qos=1)
            await _until(lambda: len(_positions(collector)) >= count, bridge)
            assert bridge.stop(signal.SIGINT) == 0, (tmp / "bridge.err").read_text()[-2000:]
    finally:
        sim.stop()
    return _positions(collector)[:count]


def _replay(tmp: pathlib.Path, recording: pathlib.Path, *config: str) -> dict[int, dict[str, Any]]:
    out = tmp / "replay.jsonl"
    result = cli("replay", str(recording), *config, "--out", str(out))
    assert result.returncode == 0, result.stderr
    return {e["seq"]: e for e in map(json.loads, out.read_text().splitlines()) if e["kind"] == "filtered"}


def _assert_equal(live: list[dict[str, Any]], replayed: dict[int, dict[str, Any]], minimum: int = 300) -> None:
    assert len(live) >= minimum
    for e in live:
        again = dict(replayed[e["seq"]])
        # the formats keep microseconds (.blf: nanoseconds); the sample clock fits its line to those
        # rounded arrival times, which stretches the rounding over a block (as test_record.py)
        assert abs(again.pop("t") - e["t"]) <= 20e-6
        assert again == {k: v for k, v in e.items() if k != "t"}, e["seq"]  # the rest bit for bit


def _recordings(tmp: pathlib.Path, suffix: str) -> list[pathlib.Path]:
    return sorted((tmp / "rec").glob(f"*{suffix}"))


@pytest.mark.parametrize("suffix", [".asc", ".blf", ".csv"])
async def test_every_format_replays_to_the_live_estimates(tmp_path: pathlib.Path, broker: PrivateBroker,
                                                          suffix: str) -> None:  # fmt: skip
    """Absolute times included: python-can's ASCReader would start an .asc at t = 0."""
    live = await _live(tmp_path, broker, suffix)
    (recording,) = _recordings(tmp_path, suffix)
    _assert_equal(live, _replay(tmp_path, recording, "--config", str(tmp_path / "bridge.toml")))


async def test_six_position_calibration_and_fixes_replay(tmp_path: pathlib.Path, broker: PrivateBroker) -> None:
    """A node with a stored six-position calibration, and a fix mid-run: replay gives the live estimates."""
    sensitivity = np.array([[206.0, 3.0, -2.0], [-1.5, 201.0, 2.5], [2.0, -3.0, 209.0]])  # counts per g
    six = Calibration(zero_g_counts=(509.0, 515.5, 507.25), counts_per_g=tuple(np.diag(sensitivity)),  # type: ignore[arg-type]
                      gravity_g=(0.0, 0.0, 1.0), noise_var_mps2=(1e-4, 1e-4, 1e-4), oversample=8,
                      source="six_position", at_rest=True, created=time.time(),
                      g_per_count=tuple(float(v) for v in np.linalg.inv(sensitivity).ravel()))  # fmt: skip
    CalibrationStore(tmp_path / "state").save(NODE, six, "six_position")
    live = await _live(tmp_path, broker, ".log", count=600, extra="[commands]\nfixes = true\n", fix_after=200)
    (recording,) = _recordings(tmp_path, ".log")
    meta = [json.loads(line) for line in (recording.parent / (recording.name + ".meta.jsonl")).read_text().splitlines()]
    assert [m["event"] for m in meta].count("fix") == 1
    assert any(m["event"] == "calibration" and m["kind"] == "six_position" and m["calibration"] for m in meta)
    _assert_equal(live, _replay(tmp_path, recording))  # the sidecar alone is enough
    # without the sidecar, --config supplies the stored six-position calibration: equal up to the fix
    (recording.parent / (recording.name + ".meta.jsonl")).unlink()
    # (the fix went out after 200 estimates had arrived)
    _assert_equal(live[:150], _replay(tmp_path, recording, "--config", str(tmp_path / "bridge.toml")), 150)
    # and the calibration matters: with neither, the replay is somewhere else
    plain = _replay(tmp_path, recording)
    apart = max(abs(plain[e["seq"]]["position"][i] - e["position"][i]) for e in live for i in range(3))
    print(f"replay without the calibration or the fix: up to {apart * 1e3:.1f} mm from the live estimates")
    assert apart > 1e-3


ORIGIN = (46.0, 7.0, 1500.0)
GEODETIC = (f"[commands]\nfixes = true\nrate_per_s = 50.0\nburst = 50\n[nodes.{NODE}.geodetic]\n"
            f'lat = {ORIGIN[0]}\nlon = {ORIGIN[1]}\nheight = {ORIGIN[2]}\nheading_deg = 0.0\nrate_hz = 10.0\ntcp = ""\n')  # fmt: skip


async def test_gps_fixes_and_refused_fixes_replay(tmp_path: pathlib.Path, broker: PrivateBroker) -> None:
    """GPS fixes (MQTT geodetic here: NMEA and gpsd fixes take the same path into the filter) and
    refused fixes (a refusal counts towards re-anchoring) are in the sidecar: replay gives the
    live estimates, bit for bit."""
    from bridge.gps import frames

    origin = frames.Origin(*ORIGIN)
    sim, ready = _sim(tmp_path, 30)
    collector, sub = await Collector.started(broker.port)
    try:
        bridge = Proc("run", "--config", str(_config(tmp_path, broker, ready["url"], ".log", GEODETIC)),
                      stderr=tmp_path / "bridge.err")  # fmt: skip
        try:
            async with aiomqtt.Client("127.0.0.1", broker.port) as client:
                for n in range(6):  # the node's own geodetic estimate, a few cm off, with a 5 cm accuracy
                    await _until(lambda n=n: len(_positions(collector)) >= 150 + 40 * n, bridge)
                    geo = json.loads(collector.topic(f"accelbridge/{NODE}/geodetic")[-1])
                    lat, lon, alt = origin.to_geodetic(np.add(geo["enu"], [0.02, -0.01, 0.005]))
                    fix = {"lat": lat, "lon": lon, "alt": alt, "h_acc": 0.05, "v_acc": 0.05}
                    await client.publish(f"accelbridge/{NODE}/fix", json.dumps(fix), qos=1)
                await _until(lambda: len(_positions(collector)) >= 420, bridge)
                here = _positions(collector)[-1]["position"]
                for _ in range(6):  # 3 m away: refused, until enough of them re-anchor the filter
                    far = {"position": [here[0] + 3.0, here[1], here[2]], "sd": 0.05}
                    await client.publish(f"accelbridge/{NODE}/fix", json.dumps(far), qos=1)
            await _until(lambda: len(_positions(collector)) >= 700, bridge)
            assert bridge.stop(signal.SIGINT) == 0, (tmp_path / "bridge.err").read_text()[-2000:]
        finally:
            bridge.stop()
    finally:
        sim.stop()
        sub.cancel()
    live = _positions(collector)[:700]
    (recording,) = _recordings(tmp_path, ".log")
    meta = [json.loads(line) for line in (recording.parent / (recording.name + ".meta.jsonl")).read_text().splitlines()]
    fixes = [m for m in meta if m["event"] == "fix"]
    assert any(m.get("source") == "gps" and m["applied"] for m in fixes), fixes
    assert any(m.get("source") != "gps" and not m["applied"] for m in fixes), fixes
    _assert_equal(live, _replay(tmp_path, recording), 600)


@pytest.mark.parametrize("suffix", [".log", ".asc"])
async def test_a_restart_never_overwrites(tmp_path: pathlib.Path, broker: PrivateBroker, suffix: str) -> None:
    digests = []
    for run in range(2):
        sim, ready = _sim(tmp_path, 30, f"sim{run}")
        try:
            cfg = _config(tmp_path, broker, ready["url"], suffix)
            result = await asyncio.to_thread(cli, "run", "--config", str(cfg), "--duration", "2.5")
            assert result.returncode == 0, result.stderr
        finally:
            sim.stop()
        files = _recordings(tmp_path, suffix)
        assert len(files) == run + 1, files
        assert f"recording to {files[-1]}" in result.stderr  # logged
        digests.append({p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in files})
    first = next(iter(digests[0]))
    assert digests[1][first] == digests[0][first]  # the first run's file, untouched


def _read_back(path: pathlib.Path) -> list[can.Message]:
    """What python-can's own reader gets from a file whose writer was killed."""
    reader = can.ASCReader(str(path), relative_timestamp=False) if path.suffix == ".asc" else can.LogReader(str(path))
    out = []
    try:
        for msg in reader:
            out.append(msg)
    except Exception:  # a torn last line or container: what came before counts
        pass
    return out


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf", ".csv"])
async def test_kill_9_loses_at_most_the_flush_bound(tmp_path: pathlib.Path, broker: PrivateBroker, suffix: str) -> None:
    sim, ready = _sim(tmp_path, 30)
    collector, subscribed = Collector(), asyncio.Event()
    sub = asyncio.create_task(collector.run(broker.port, subscribed))
    try:
        await asyncio.wait_for(subscribed.wait(), 10)
        bridge = Proc("run", "--config", str(_config(tmp_path, broker, ready["url"], suffix)),
                      stderr=tmp_path / "bridge.err")  # fmt: skip
        try:
            await _until(lambda: len(_positions(collector)) >= 300, bridge)  # 3 s of samples
            killed_at = time.time()
            bridge.proc.kill()
            bridge.proc.wait(10)
        finally:
            bridge.stop()
    finally:
        sim.stop()
        sub.cancel()
    (recording,) = _recordings(tmp_path, suffix)
    frames = _read_back(recording)
    assert len(frames) > 300
    last = max(m.timestamp for m in frames)
    print(f"kill -9, {suffix}: {killed_at - last:.3f} s lost")  # docs/decisions/recording.md (-s shows it)
    assert killed_at - last <= LOSS_BOUND_S, (killed_at - last, len(frames))
