"""Old against new `accelbridge replay` of one log, alternating, in one session; and python-can's
LogReader merely iterating the same file, in the same rounds.

    python tools/replay_ab.py LOG OLD [NEW] [--rounds 3] [--dir DIR]

Exports OLD and NEW (default HEAD) with `git archive` into DIR (a temporary folder by default),
gives each this checkout's compiled estimator (the two must have the same estimator.py: it says
so when they do not), then runs `replay LOG --out ...` old, new, LogReader, old, new, ... with
this interpreter and prints each run's wall and CPU seconds (user + system of the whole
process), the medians, and whether old and new wrote the same bytes. On a shared machine the CPU
seconds are the steadier figure; compare only within one session.
"""

from __future__ import annotations

import argparse
import filecmp
import os
import pathlib
import resource
import statistics
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent
ESTIMATOR = "bridge/pipeline/estimator.py"


def _export(rev: str, tree: pathlib.Path) -> None:
    tree.mkdir(parents=True)
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", rev], check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(tree)], input=archive, check=True)
    for built in (ROOT / "bridge" / "pipeline").glob("estimator.*.so"):
        (tree / "bridge" / "pipeline" / built.name).write_bytes(built.read_bytes())
    if (tree / ESTIMATOR).read_bytes() != (ROOT / ESTIMATOR).read_bytes():
        print(f"replay_ab: {rev}'s {ESTIMATOR} differs from this checkout's: its compiled module is not its own",
              file=sys.stderr)  # fmt: skip


def _timed(argv: list[str], cwd: pathlib.Path) -> tuple[float, float]:
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run(argv, cwd=cwd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                   env={**os.environ, "PYTHONDONTWRITEBYTECODE": "1"})  # fmt: skip
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log", type=pathlib.Path)
    ap.add_argument("old")
    ap.add_argument("new", nargs="?", default="HEAD")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--dir", type=pathlib.Path)
    args = ap.parse_args()
    if not args.log.is_file() or args.rounds < 1:
        ap.error("LOG must be a file and --rounds at least 1")
    log = args.log.resolve()
    directory = args.dir or pathlib.Path(tempfile.mkdtemp(prefix="accelbridge-replay-ab-"))
    trees = {side: directory / side for side in ("old", "new")}
    for side, rev in (("old", args.old), ("new", args.new)):
        if not trees[side].exists():
            _export(rev, trees[side])
    runs: dict[str, list[tuple[float, float]]] = {"old": [], "new": [], "LogReader": []}
    for r in range(1, args.rounds + 1):
        for side, tree in trees.items():
            argv = [sys.executable, "-m", "bridge.cli", "replay", str(log), "--out", str(directory / f"{side}.jsonl"),
                    "--no-progress"]  # fmt: skip
            runs[side].append(_timed(argv, tree))
        code = f"import can; sum(1 for _ in can.LogReader({str(log)!r}))"
        runs["LogReader"].append(_timed([sys.executable, "-c", code], directory))
        print(f"round {r}: " + ", ".join(f"{k} {v[-1][0]:.2f} s wall, {v[-1][1]:.2f} s CPU" for k, v in runs.items()),
              flush=True)  # fmt: skip
    same = filecmp.cmp(directory / "old.jsonl", directory / "new.jsonl", shallow=False)
    print(f"old and new wrote the same bytes: {same}")
    for k, v in runs.items():
        print(
            f"median {k}: {statistics.median(w for w, _ in v):.2f} s wall, {statistics.median(c for _, c in v):.2f} s CPU"
        )
    old_cpu, new_cpu = (statistics.median(c for _, c in runs[s]) for s in ("old", "new"))
    print(f"new against old (CPU): {old_cpu / new_cpu:.2f}x; against LogReader iterating: "
          f"{statistics.median(c for _, c in runs['LogReader']) / new_cpu:.2f}x; load average {os.getloadavg()}")  # fmt: skip
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
