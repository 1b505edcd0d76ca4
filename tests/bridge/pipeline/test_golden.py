"""Replay output before and after the one estimator (one source): the estimates of
tests/bridge/pipeline/golden_trace.py's trace, recorded by the code before it (the C kernel in raw mode,
node.py's numpy filter in position mode; `python -m tests.bridge.pipeline.golden_trace OUT` at commit
34ade34; re-recorded when the bias learner came to commit a rest sample against the bias at its
commit, docs/decisions/pipeline.md "Bias as a separate estimator": raw nodes' positions moved up
to 11 mm, discrete fields, times and counters the same), against today's estimator, compiled and interpreted. Discrete fields and times the
same (times to TIME_EQUAL_S); numbers within 1e-9 relative (the position-mode filter then was numpy's matmul order,
now the written-out one: 1e-13 apart); the counters the same."""

from __future__ import annotations

import gzip
import json
import pathlib
from typing import Any

import pytest

from tests.bridge.pipeline import golden_trace
from tests.support import KERNELS

GOLDEN = pathlib.Path(__file__).parent / "data" / "estimator_golden.json.gz"
#: The simulator's arrivals are exact, so sample times fitted to them (pipeline/sample_clock.py) are the
#: recorded anchor + k * period but for rounding: 1.7e9 s carries 2.4e-7 s of it.
TIME_EQUAL_S = 1e-6


@pytest.mark.parametrize("kernel", KERNELS)
def test_the_trace_gives_what_it_gave_before(kernel: bool, tmp_path: pathlib.Path) -> None:
    with gzip.open(GOLDEN, "rt") as f:
        before: dict[str, Any] = json.load(f)
    estimates, disp = golden_trace.run(tmp_path, kernel=kernel)
    now = json.loads(json.dumps(golden_trace.record(estimates, disp)))  # (JSON's keys and lists, as recorded)
    assert len(now["estimates"]) == len(before["estimates"]) > 10000
    numbers = 0
    for a, b in zip(now["estimates"], before["estimates"], strict=True):
        assert a[:4] == b[:4]  # node, seq, kind, stationary
        assert abs(a[4] - b[4]) <= TIME_EQUAL_S, (a, b)
        if len(b) > 5:
            numbers += 1
            for x, y in zip(a[5], b[5], strict=True):
                assert abs(x - y) <= 1e-9 * max(1.0, abs(y)), (a, b)
    assert numbers > 1000
    for node, counters in now["counters"].items():  # counters added since are 0 on this trace
        assert counters == {**dict.fromkeys(counters, 0), **before["counters"][node]}
    assert before["counters"]["1"]["diverged"] == 1 and before["counters"]["1"]["fixes"] == 1
    assert before["counters"]["2"]["truncated"] == 1 and before["counters"]["1"]["rewinds"] > 0
    assert {row[2] for row in before["estimates"] if row[0] == 3} == {"filtered", "smoothed"}  # position mode
