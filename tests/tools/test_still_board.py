"""tools/still_board.py as docs/accuracy.md runs it, where the recording is not."""

from __future__ import annotations

import pathlib
import subprocess
import sys

from tests.support import REPO


def test_a_missing_recording_is_one_line_exit_2(tmp_path: pathlib.Path) -> None:
    missing = tmp_path / "stationary_100hz.csv"
    done = subprocess.run([sys.executable, "tools/still_board.py", "--csv", str(missing)], capture_output=True,
                          text=True, cwd=REPO, timeout=60)  # fmt: skip
    assert done.returncode == 2, done.stderr
    assert done.stderr.strip().splitlines() == [done.stderr.strip()]
    assert done.stderr.startswith(f"still_board: error: --csv {missing}: no such file")
