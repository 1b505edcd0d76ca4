"""Offline: the simulator writes a log, `accelbridge replay` runs the live pipeline over it."""

from __future__ import annotations

import json
import pathlib

import jsonschema
import numpy as np
import pytest

from tests.support import REPO, cli, read_truth

SCHEMA = json.loads((REPO / "bridge" / "estimate.schema.json").read_text())


def _simulate(tmp: pathlib.Path, suffix: str, *extra: str) -> tuple[pathlib.Path, pathlib.Path]:
    log, truth = tmp / f"run{suffix}", tmp / "truth.csv"
    result = cli("sim", "--transport", "file", "--out", str(log), "--truth", str(truth), "--node", "5",
                 "--node", "6", "--duration", "20", "--seed", "3", *extra)  # fmt: skip
    assert result.returncode == 0, result.stderr
    return log, truth


def _lines(path: pathlib.Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def _rms(estimates: list[dict], truth: dict) -> float:
    err = [np.linalg.norm(np.subtract(e["position"], truth[e["node"], e["seq"]])) for e in estimates]
    return float(np.sqrt(np.mean(np.square(err))))


def _rms_of_zero(estimates: list[dict], truth: dict) -> float:
    """The trivial estimator's score on the same samples: always at the origin (never moved)."""
    return float(np.sqrt(np.mean([np.sum(np.square(truth[e["node"], e["seq"]])) for e in estimates])))


#: RMS position error (m) of the replayed raw-mode estimates, seed 3, 20 s, as measured:
#: the bound is twice this. The estimator that always answers zero scores 0.44-0.86 m on these.
#: Measured with the test's own commands (sim --transport file ... --seed 3; replay), printing _rms.
RAW_RMS_M = {("filtered", 5): 0.058, ("filtered", 6): 0.028, ("smoothed", 5): 0.048, ("smoothed", 6): 0.020}


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf", ".bin"])
def test_replay_tracks_truth_and_is_deterministic(tmp_path: pathlib.Path, suffix: str) -> None:
    log, truth_path = _simulate(tmp_path, suffix)
    out1, out2 = tmp_path / "a.jsonl", tmp_path / "b.jsonl"
    r1 = cli("replay", str(log), "--out", str(out1))
    r2 = cli("replay", str(log), "--out", str(out2))
    assert r1.returncode == 0 and r2.returncode == 0, r1.stderr
    assert out1.read_bytes() == out2.read_bytes()
    summary = json.loads(r1.stderr.strip().splitlines()[-1])
    assert summary["errors"] == {}
    lines = _lines(out1)
    for e in lines[::97]:
        jsonschema.validate(e, SCHEMA)
    truth = read_truth(truth_path)
    for (kind, node), measured in RAW_RMS_M.items():
        mine = [e for e in lines if e["kind"] == kind and e["node"] == node]
        assert len(mine) > 500, (kind, node, len(mine))
        rms, zero = _rms(mine, truth), _rms_of_zero(mine, truth)
        assert rms < 2 * measured, (kind, node, rms)
        assert rms < zero / 8, (kind, node, rms, zero)  # far better than answering "at the origin"
    # every sample from the one that completes the 1 s calibration on has a filtered estimate, in order
    filtered = [e["seq"] for e in lines if e["kind"] == "filtered" and e["node"] == 5]
    assert filtered == list(range(filtered[0], filtered[0] + len(filtered)))
    samples = sum(1 for node, _ in truth if node == 5)
    assert len(filtered) == samples - 99


def test_smoother_beats_the_filter(tmp_path: pathlib.Path) -> None:
    """With noise alone (no scale errors, which no smoother can see), RTS over each motion segment
    is closer to the truth than the causal filter."""
    log, truth_path = _simulate(tmp_path, ".log", "--profile", "noise-only")
    out = tmp_path / "a.jsonl"
    assert cli("replay", str(log), "--out", str(out)).returncode == 0
    truth, lines = read_truth(truth_path), _lines(out)
    smoothed = {(e["node"], e["seq"]): e for e in lines if e["kind"] == "smoothed"}
    filt = [e for e in lines if e["kind"] == "filtered" and (e["node"], e["seq"]) in smoothed]

    def rms(items: list[dict]) -> float:
        return float(
            np.sqrt(np.mean([np.sum(np.subtract(e["position"], truth[e["node"], e["seq"]]) ** 2) for e in items]))
        )

    assert rms([smoothed[e["node"], e["seq"]] for e in filt]) < rms(filt)


def test_position_mode_replay(tmp_path: pathlib.Path) -> None:
    log, truth_path = _simulate(tmp_path, ".log", "--mode", "position", "--profile", "ideal")
    out = tmp_path / "p.jsonl"
    result = cli("replay", str(log), "--out", str(out))
    assert result.returncode == 0, result.stderr
    truth, lines = read_truth(truth_path), [e for e in _lines(out) if e["kind"] == "filtered"]
    assert len(lines) > 3000
    # measured with an ideal sensor: node 5 0.295 m, node 6 0.185 m; the zero estimator 0.84 and 0.55 m
    for node, measured in ((5, 0.295), (6, 0.185)):
        mine = [e for e in lines if e["node"] == node]
        rms, zero = _rms(mine, truth), _rms_of_zero(mine, truth)
        assert rms < 1.25 * measured, (node, rms)
        assert rms < zero / 2, (node, rms, zero)


def test_corrupt_tail_is_reported_not_fatal(tmp_path: pathlib.Path) -> None:
    log, _ = _simulate(tmp_path, ".bin")
    data = log.read_bytes()
    noisy = tmp_path / "noisy.bin"
    rng = np.random.default_rng(1)
    buf = bytearray(data)
    for i in rng.integers(0, len(buf), 200):
        buf[i] ^= 1 << int(rng.integers(0, 8))
    noisy.write_bytes(bytes(buf))
    out = tmp_path / "n.jsonl"
    result = cli("replay", str(noisy), "--out", str(out))
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stderr.strip().splitlines()[-1])
    assert sum(summary["errors"].values()) >= 100  # most flips hit a frame and are counted
    assert len(out.read_text().splitlines()) > 3000  # the rest still goes through


CANDUMP_LINES = """\
(1700000000.000000) vcan0 105#01011003803E0000 R
(1700000000.001000) can1 185#0000A41F5E20A42C

(1700000000.002000) vcan0 185#0100A41F5E20A42C T
(1700000000.003000) vcan0 00000185#0200A41F5E20A42C R
(1700000000.004000) vcan0 185#R R
(1700000000.005000) vcan0 185#R8 R
(1700000000.006000) vcan0 185##10300A41F5E20A42C R
(1700000000.007000) vcan0 20000080#0000000000000000 R
(1700000000.008000) 3 185#0300a41f5e20a42c R
(1700000000.009000) vcan0 185#0400A41F5E20 R
"""


def test_candump_fast_path_reads_like_python_can(tmp_path: pathlib.Path) -> None:
    """Every kind of candump line, through bridge's parser and through python-can's reader."""
    import can

    from bridge.sources.logfiles import LogSkip, read_frames
    from protocol import decode_can

    log = tmp_path / "mixed.log"
    log.write_text(CANDUMP_LINES)
    ours = list(read_frames(log))
    theirs = [(m.timestamp, decode_can(m.arbitration_id, m.data, is_extended_id=m.is_extended_id,
                                       is_remote_frame=m.is_remote_frame, is_error_frame=m.is_error_frame))
              for m in can.CanutilsLogReader(str(log))]  # fmt: skip
    assert ours == theirs
    assert len(ours) == 10 and sum(not hasattr(e, "kind") for _, e in ours) >= 4  # messages and refusals both
    log.write_text(CANDUMP_LINES + "(1700000000.010000) vcan0 18G#00 R\n" + CANDUMP_LINES)
    read = list(read_frames(log))
    # a bad line is skipped (a torn line must not end the file), the rest still read
    assert len(read) == 21 and isinstance(read[10][1], LogSkip) and "line 12" in read[10][1].reason
    assert [r for i, r in enumerate(read) if i != 10] == ours + ours
