"""The `accelbridge` command itself: its version and its refusals."""

from __future__ import annotations

import json
import pathlib
import re
import select
import subprocess
import sys
import time
import tomllib
from importlib.metadata import version

import paho.mqtt.client as mqtt

from tests.support import REPO, PrivateBroker, cli


def test_version_is_the_installed_distributions() -> None:
    done = cli("--version")
    assert done.returncode == 0
    assert done.stdout.strip() == f"accelbridge {version('accelbridge')}"


def test_the_version_is_pyprojects_and_the_changelogs_top_section() -> None:
    """One source, pyproject.toml; while CHANGELOG.md's top section is unreleased the version is
    that release's .dev0, and a release drops the .dev0 as it dates the section."""
    declared = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["version"]
    assert version("accelbridge") == declared, "the installed metadata is stale: pip install -e ."
    top = re.search(r"^## (\S+) \((.+)\)$", (REPO / "CHANGELOG.md").read_text(), re.MULTILINE)
    assert top is not None
    release, when = top.groups()
    assert declared == (f"{release}.dev0" if when == "unreleased" else release), (declared, top.group(0))


def test_unknown_subcommand_is_one_line_exit_2() -> None:
    done = cli("no-such-command")
    assert done.returncode == 2
    assert "Traceback" not in done.stderr
    assert len(done.stderr.strip().splitlines()) <= 2  # argparse's usage line and its error


def test_watch_into_a_closed_pipe_exits_quietly(broker: PrivateBroker) -> None:
    """`accelbridge watch --json | head -1`: the pipe closes inside watch's TaskGroup, which
    wraps the BrokenPipeError in an ExceptionGroup: exit 0 without a traceback, as `decode`."""
    watch = subprocess.Popen(
        [sys.executable, "-m", "bridge.cli", "watch", "--url", broker.url, "--json", "--every", "0.01"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=REPO,
    )  # fmt: skip
    pub = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2)
    pub.connect("127.0.0.1", broker.port)
    pub.loop_start()
    try:
        seq, first = 0, ""
        while watch.poll() is None:  # publish until watch has printed a line and then given up
            seq += 1
            est = {"node": 3, "t": 1700000000.0 + seq / 100, "seq": seq, "kind": "filtered",
                   "position": [0.0, 0.0, 0.0], "velocity": [0.0, 0.0, 0.0], "acceleration": [0.0, 0.0, 0.0],
                   "std": [0.01, 0.01, 0.01], "stationary": True, "timeline": 1700000000000, "schema": 1}  # fmt: skip
            pub.publish("accelbridge/3/position", json.dumps(est), qos=1).wait_for_publish(5)
            if not first and seq % 10 == 0 and select.select([watch.stdout], [], [], 0.05)[0]:
                assert watch.stdout is not None
                first = watch.stdout.readline().decode()
                watch.stdout.close()  # the reader goes away, as head does
            assert seq < 20000, "watch never printed or never stopped"
            time.sleep(0.01)
        assert watch.stderr is not None
        err = watch.stderr.read().decode()
    finally:
        pub.loop_stop()
        pub.disconnect()
        if watch.poll() is None:
            watch.kill()
        watch.wait(10)
    assert json.loads(first)["node"] == 3
    assert "Traceback" not in err, err
    assert watch.returncode == 0, err


def test_cmd_refuses_an_unknown_command_name_before_connecting() -> None:
    """Exit 2 for a bad argument (docs/client.md), not 1 after waiting for the answer of a bridge."""
    done = cli("cmd", "1", "strat", "--url", "mqtt://127.0.0.1:1")  # no broker there: never reached
    assert done.returncode == 2, done.stderr
    assert done.stderr.strip().splitlines() == [
        "accelbridge cmd: error: unknown command 'strat' (one of calibrate, recalibrate, request_status, "
        "reset_integrator, set_mode, set_oversample, set_period, start, stop)"
    ]


def test_watch_says_when_the_broker_is_never_reached() -> None:
    """Was silent: no line at all, and exit 0 at --duration (or never, without it)."""
    done = cli("watch", "--url", "mqtt://127.0.0.1:1", "--json", "--duration", "30", timeout=60)
    assert done.returncode == 2, done.stderr
    assert done.stderr.strip().splitlines() == [
        "accelbridge watch: error: cannot reach the broker at mqtt://127.0.0.1:1 within 5 s"
    ]


def test_check_warns_of_a_uart_device_that_does_not_exist(tmp_path: pathlib.Path) -> None:
    """A typo in /dev/ttyUSB0 passed `run --check` in silence; it is a warning, not an error (the
    adapter may be plugged in later), and the config is still ok."""
    cfg = tmp_path / "bridge.toml"
    cfg.write_text('[[sources]]\ntype = "uart"\nport = "/dev/ttyUSBX9"\n')
    done = cli("run", "--config", str(cfg), "--check")
    assert done.returncode == 0, done.stderr
    assert done.stderr.strip().splitlines() == [
        "accelbridge run: warning: sources[0].port: /dev/ttyUSBX9 does not exist (yet): the source retries until it does"
    ]
    assert done.stdout.startswith(f"{cfg}: ok")
