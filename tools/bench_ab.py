"""Old against new `make bench`, alternating, in one session: the "not slower" check of a change.

    python tools/bench_ab.py OLD [NEW] [--rounds 5] [--dir DIR]
    python tools/bench_ab.py --summarise DIR

Clones this repository twice into DIR (a temporary folder by default) at OLD and NEW (default
HEAD), builds each one's venv (`make venv`), then runs `make bench` old, new, old, new, ...
`--rounds` times each and prints every run's pipeline samples/s (1, 8 and 64 nodes) and
end-to-end p50 latency (4 and 16 boards x 1 kHz), and the medians with new against old. Each
run's log stays in DIR. Run it on a quiet machine: it takes about 3 minutes per run.
"""

from __future__ import annotations

import argparse
import pathlib
import re
import statistics
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent
PIPE_ROW = re.compile(r"^\| (1|8|64) \| \d+ \| ([\d,]+) \|", re.M)
E2E_ROW = re.compile(r"^\| (4|16) x 1,000 Hz \|.*?\| ([\d.]+)/[\d.]+ \| \d+ % \|", re.M)


def parse(text: str) -> dict[str, float]:
    """The figures of one `make bench` log: samples/s per node count, e2e p50 ms per board count."""
    out = {f"samples/s {n} nodes": float(v.replace(",", "")) for n, v in PIPE_ROW.findall(text)[:3]}
    out.update({f"e2e p50 ms {n}x1kHz": float(v) for n, v in E2E_ROW.findall(text)})
    return out


def summarise(directory: pathlib.Path) -> int:
    runs = sorted(directory.glob("bench-*-*.log"), key=lambda p: p.stat().st_mtime)
    if not runs:
        print(f"bench_ab: no bench-*.log in {directory}", file=sys.stderr)
        return 2
    figures: dict[str, list[dict[str, float]]] = {"old": [], "new": []}
    for log in runs:
        side = log.stem.split("-")[1]
        got = parse(log.read_text())
        figures[side].append(got)
        print(f"{log.stem}: " + ", ".join(f"{k} {v:,.1f}" if "ms" in k else f"{k} {v:,.0f}" for k, v in got.items()))
    print()
    for key in figures["old"][0] if figures["old"] else []:
        old = statistics.median(r[key] for r in figures["old"] if key in r)
        new = statistics.median(r[key] for r in figures["new"] if key in r)
        print(f"median {key}: old {old:,.2f}, new {new:,.2f} ({(new / old - 1) * 100:+.1f} %)")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("old", nargs="?")
    ap.add_argument("new", nargs="?", default="HEAD")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--dir", type=pathlib.Path)
    ap.add_argument("--summarise", type=pathlib.Path, metavar="DIR", help="only print the figures of DIR's logs")
    args = ap.parse_args()
    if args.summarise:
        return summarise(args.summarise)
    if not args.old or args.rounds < 1:
        ap.error("give OLD (a commit) and --rounds >= 1")
    directory = args.dir or pathlib.Path(tempfile.mkdtemp(prefix="accelbridge-ab-"))
    directory.mkdir(parents=True, exist_ok=True)
    for side, rev in (("old", args.old), ("new", args.new)):
        tree = directory / side
        if not tree.exists():
            subprocess.run(["git", "clone", "-q", str(ROOT), str(tree)], check=True)
            subprocess.run(["git", "-C", str(tree), "checkout", "-q", rev], check=True)
        subprocess.run(["make", "-C", str(tree), "venv"], check=True, stdout=subprocess.DEVNULL)
    for r in range(1, args.rounds + 1):
        for side in ("old", "new"):
            log = directory / f"bench-{side}-{r}.log"
            t0 = time.strftime("%H:%M:%S")
            with log.open("w") as fh:
                rc = subprocess.run(
                    ["make", "-C", str(directory / side), "bench"], stdout=fh, stderr=subprocess.STDOUT
                ).returncode
            print(f"{side} round {r}: {t0} - {time.strftime('%H:%M:%S')}, rc {rc}", flush=True)
            if rc:
                print(f"bench_ab: make bench failed in {directory / side} (log {log})", file=sys.stderr)
                return 1
    return summarise(directory)


if __name__ == "__main__":
    sys.exit(main())
