"""The real still board (../shared/data/metamotionr-stationary) through `accelbridge replay`, as a
user would run it: the recording's accelerations (g) become an ideal LIS3L02AL's 10-bit sums
(bridge/evaluation/stance.py's to_counts: datasheet noise, 8 conversions summed, clipped at
+-2 g), written as a candump log (a STATUS frame, then one RAW_SAMPLE per row at the row's own
time), replayed by the CLI, and scored: the board lies still, so every published position is
its error.

    python tools/still_board.py [--csv PATH] [--config CFG] [--keep DIR]

prints, per estimate kind (filtered, smoothed): the largest distance from the start, the share
of estimates flagged stationary, and the std's honesty (per axis and estimate: share with
|position| <= 2 std, median |position| / std).
"""

from __future__ import annotations

import argparse
import csv
import json
import pathlib
import subprocess
import sys
import tempfile

import numpy as np

from bridge.evaluation.stance import to_counts
from protocol import Mode, RawSample, Status, StatusFlag, encode_can
from protocol.messages import PROTOCOL_VERSION

DEFAULT_CSV = pathlib.Path("../shared/data/metamotionr-stationary/stationary_100hz.csv")
NODE = 1
OVERSAMPLE = 8


def write_log(src: pathlib.Path, dst: pathlib.Path) -> int:
    with src.open(newline="") as fh:
        reader = csv.reader(fh)
        next(reader)
        rows = [row for row in reader if row]
    t = np.array([float(r[0]) / 1e3 for r in rows])
    accel = np.array([[float(x) for x in r[3:6]] for r in rows])
    sums = to_counts(accel, OVERSAMPLE)
    period_us = round(1e6 * float(np.median(np.diff(t))))
    lines = []
    status = Status(NODE, PROTOCOL_VERSION, Mode.RAW, OVERSAMPLE, StatusFlag.STREAMING, period_us)
    for k, msg in [(0, status)] + [(k, RawSample(NODE, k & 0xFFFF, *map(int, s))) for k, s in enumerate(sums)]:
        can_id, data = encode_can(msg)
        lines.append(f"({t[k]:.6f}) vcan0 {can_id:03X}#{data.hex().upper()}\n")
    dst.write_text("".join(lines))
    return len(sums)


def score(jsonl: pathlib.Path) -> dict[str, dict[str, float]]:
    out: dict[str, dict[str, float]] = {}
    estimates = [json.loads(line) for line in jsonl.read_text().splitlines() if line.strip()]
    for kind in ("filtered", "smoothed"):
        mine = [e for e in estimates if e["kind"] == kind]
        if not mine:
            continue
        pos = np.array([e["position"] for e in mine])
        std = np.maximum(np.array([e["std"] for e in mine]), 1e-12)
        dist = np.linalg.norm(pos - pos[0], axis=1)
        err = np.abs(pos)
        out[kind] = {
            "estimates": len(mine),
            "max_distance_from_start_mm": 1e3 * float(dist.max()),
            "final_distance_mm": 1e3 * float(dist[-1]),
            "stationary_share": float(np.mean([bool(e["stationary"]) for e in mine])),
            "cover2sd": float(np.mean(err <= 2 * std)),
            "median_err_over_std": float(np.median(err / std)),
            "median_std_mm": 1e3 * float(np.median(std)),
        }
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--csv", type=pathlib.Path, default=DEFAULT_CSV)
    p.add_argument("--config", type=pathlib.Path, help="bridge config for the replay")
    p.add_argument("--keep", type=pathlib.Path, help="keep the log and the JSONL in this directory")
    args = p.parse_args()
    if not args.csv.is_file():  # from a worktree ../shared is not there: one line, not a traceback
        print(f"still_board: error: --csv {args.csv}: no such file (the recording: ../shared/data/README.md; "
              "give its path with --csv)", file=sys.stderr)  # fmt: skip
        return 2
    with tempfile.TemporaryDirectory() as tmp:
        d = args.keep or pathlib.Path(tmp)
        d.mkdir(parents=True, exist_ok=True)
        log, jsonl = d / "still.log", d / "still.jsonl"
        n = write_log(args.csv, log)
        cmd = [str(pathlib.Path(sys.executable).with_name("accelbridge")), "replay", str(log), "--no-progress",
               "--out", str(jsonl)] + (["--config", str(args.config)] if args.config else [])  # fmt: skip
        done = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if done.returncode != 0:
            print(done.stderr, file=sys.stderr)
            return done.returncode
        print(json.dumps({"rows": n, "replay": " ".join(cmd[1:]), "scores": score(jsonl)}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
