"""The simulator runs without the bridge: `python -m device_sim` with `bridge` made unimportable."""

from __future__ import annotations

import json
import subprocess
import sys

from tests.support import REPO

#: runs device_sim's main with every import of `bridge` failing
NO_BRIDGE = "import runpy, sys; sys.modules['bridge'] = None; sys.argv[0] = 'device_sim'; " \
            "runpy.run_module('device_sim', run_name='__main__')"  # fmt: skip


def _sim(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-c", NO_BRIDGE, *args], capture_output=True, text=True, cwd=REPO, timeout=60
    )


def test_simulator_runs_without_the_bridge(tmp_path) -> None:  # type: ignore[no-untyped-def]
    out = tmp_path / "run.log"
    done = _sim("--transport", "file", "--out", str(out), "--duration", "1", "--node", "3")
    assert done.returncode == 0, done.stderr
    events = [json.loads(line) for line in done.stdout.splitlines() if line.startswith("{")]
    assert events[-1]["event"] == "done"
    assert out.stat().st_size > 0


def test_simulator_usage_errors_are_one_line_exit_2() -> None:
    bad = _sim("--oversample", "99")
    assert bad.returncode == 2
    assert bad.stderr.strip().splitlines() == ["device_sim: error: --oversample must be 1..64 (got 99)"]


def test_out_of_range_ports_and_times_are_one_line_exit_2() -> None:
    """argparse takes any int or float: a port past 65535 was a bind() traceback, a negative or
    nan --duration a run that exited 0 having sent nothing."""
    for argv, line in (
        (["--transport", "socketcand", "--port", "99999"], "--port must be 0..65535 (got 99999)"),
        (["--transport", "uart-tcp", "--port", "-1"], "--port must be 0..65535 (got -1)"),
        (["--transport", "uart-tcp", "--gps", "1", "--gps-port", "70000"], "--gps-port must be 0..65535 (got 70000)"),
        (
            ["--transport", "file", "--out", "x.log", "--duration", "-3"],
            "--duration must be a number of seconds > 0 (got -3)",
        ),
        (
            ["--transport", "file", "--out", "x.log", "--duration", "nan"],
            "--duration must be a number of seconds > 0 (got nan)",
        ),
        (
            ["--transport", "file", "--out", "x.log", "--temp-ramp", "nan"],
            "--temp-ramp must be a finite number (got nan)",
        ),
        (
            ["--transport", "file", "--out", "x.log", "--precompute"],
            "--precompute sends in real time: not with --transport file or --fast",
        ),
    ):
        bad = _sim(*argv)
        assert bad.returncode == 2, (argv, bad.stderr)
        assert bad.stderr.strip().splitlines() == [f"device_sim: error: {line}"], argv
        assert bad.stdout == "", argv  # refused before the transport opened
