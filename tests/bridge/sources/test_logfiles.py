"""Unreadable input files: `decode` and `replay` never give a traceback.

A file with some junk lines is read with them skipped and counted; a file in which nothing reads
as a frame is not a log (one line, exit 2); a truncated binary or text log yields what it holds."""

from __future__ import annotations

import json
import pathlib
import subprocess
import sys
import tempfile

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bridge import cli as bridge_cli
from tests.support import REPO, cli

SUFFIXES = [".log", ".asc", ".blf", ".csv", ".bin"]


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str]:
    code, _, err = _run3(capsys, *argv)
    return code, err


def _run3(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    """`accelbridge ARGV` in this process: anything uncaught would be the traceback a user sees."""
    capsys.readouterr()
    code = bridge_cli.main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(junk=st.binary(min_size=0, max_size=3000), suffix=st.sampled_from(SUFFIXES))
def test_junk_bytes_decode_and_replay_without_a_traceback(capsys: pytest.CaptureFixture[str], junk: bytes,
                                                          suffix: str) -> None:  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        path = pathlib.Path(tmp) / f"junk{suffix}"
        path.write_bytes(junk)
        for argv in (["decode", str(path)], ["replay", str(path), "--out", str(pathlib.Path(tmp) / "o.jsonl")]):
            code, err = _run(capsys, *argv)
            assert code in (0, 2), err
            if code == 2:
                assert len(err.strip().splitlines()) == 1 and err.startswith(f"accelbridge {argv[0]}: error: ")


def test_binary_junk_log_is_exit_2_in_a_subprocess(tmp_path: pathlib.Path) -> None:
    path = tmp_path / "junk.log"
    path.write_bytes(bytes(range(256)) * 64)
    for command in ("decode", "replay"):
        result = cli(command, str(path))
        assert result.returncode == 2, result.stderr
        assert "Traceback" not in result.stderr
        assert result.stderr.strip().splitlines() == [
            f"accelbridge {command}: error: {path}: not a candump file: "
            + result.stderr.split("not a candump file: ")[1].strip()
        ]


@pytest.mark.parametrize(("suffix", "named"), [(".asc", "an asc"), (".csv", "a csv"), (".log", "a candump")])
def test_a_file_that_is_no_log_is_named_with_its_article(tmp_path: pathlib.Path, capsys: pytest.CaptureFixture[str],
                                                         suffix: str, named: str) -> None:  # fmt: skip
    path = tmp_path / f"words{suffix}"
    path.write_bytes(b"\xff\xfe not text\n" * 40)  # (an .asc passes over text lines that are not frames)
    code, err = _run(capsys, "decode", str(path))
    assert code == 2 and f"{path}: not {named} file: " in err, err


def _simulated(tmp: pathlib.Path, suffix: str) -> pathlib.Path:
    log = tmp / f"run{suffix}"
    result = cli("sim", "--transport", "file", "--out", str(log), "--node", "5", "--duration", "4", "--seed", "1")
    assert result.returncode == 0, result.stderr
    return log


def test_some_junk_lines_are_skipped_and_counted(tmp_path: pathlib.Path, capsys: pytest.CaptureFixture[str]) -> None:
    for suffix in (".log", ".csv"):
        log = _simulated(tmp_path, ".log")
        if suffix == ".csv":  # the same frames in python-can's CSV format
            subprocess.run([sys.executable, "-c", (
                "import can,sys\nw=can.CSVWriter(sys.argv[2])\n"
                "for m in can.LogReader(sys.argv[1]): w.on_message_received(m)\nw.stop()")
                , str(log), str(tmp_path / "run.csv")], check=True, cwd=REPO)  # fmt: skip
            log = tmp_path / "run.csv"
        lines = log.read_bytes().splitlines(keepends=True)
        noisy = tmp_path / f"noisy{suffix}"
        junk = [b"\xff\xfe garbage \x00\n", b"(not a time) vcan0 zz#qq\n", b"1,2,3\n"]
        noisy.write_bytes(b"".join(lines[:50] + junk + lines[50:]))
        _, clean, _ = _run3(capsys, "decode", str(log))
        code, dirty, err = _run3(capsys, "decode", str(noisy))
        assert code == 0, err
        summary = json.loads(err.strip().splitlines()[-1])
        assert summary["skipped_lines"] == 3
        assert dirty == clean  # every frame still read


@pytest.mark.parametrize("suffix", [".blf", ".asc", ".log"])
def test_truncated_logs_read_what_they_hold(tmp_path: pathlib.Path, suffix: str,
                                            capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    log = _simulated(tmp_path, suffix)
    data = log.read_bytes()
    code, full, _ = _run3(capsys, "decode", str(log))
    assert code == 0
    for cut in (10, 100, 150, len(data) // 3, len(data) // 2, len(data) - 7):
        short = tmp_path / f"cut{suffix}"
        short.write_bytes(data[:cut])
        for argv in (["decode", str(short)], ["replay", str(short), "--out", str(tmp_path / "o.jsonl")]):
            code, out, err = _run3(capsys, *argv)
            assert code in (0, 2), err
            if code == 2:
                assert len(err.strip().splitlines()) == 1
            elif argv[0] == "decode":
                assert full.startswith(out.rsplit("\n", 2)[0])  # a prefix of the whole (a torn last line aside)


SIDECAR_JUNK = [
    b"\xff\xfe\x00",
    b"[1, 2]",
    b'"fix"',
    b'{"event": "fix", "node": 5, "after_t": "soon", "after_n": 1, "position": [0, 0, 0], "sd": [1, 1, 1]}',
    b'{"event": "fix", "node": 5, "after_t": 1.0, "after_n": 1, "position": [0, 0], "sd": [1, 1, 1]}',
    b'{"event": "fix", "node": true, "after_t": 1.0, "after_n": 1, "position": [0, 0, 0], "sd": [1, 1, 1]}',
    b'{"event": "calibration", "node": 5, "kind": "six_position", "calibration": {"zero_g_counts": 3}}',
    b'{"event": "calibration", "node": 5, "kind": "rest", "calibration": {"bogus": 1}}',
]


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(extra=st.lists(st.binary(max_size=200).filter(lambda b: b"\n" not in b and b"\r" not in b), max_size=5))
def test_a_junk_sidecar_is_counted_not_fatal(tmp_path_factory: pytest.TempPathFactory,
                                             capsys: pytest.CaptureFixture[str], extra: list[bytes]) -> None:  # fmt: skip
    tmp = tmp_path_factory.mktemp("sidecar")
    log = tmp / "run.log"
    log.write_text(CANDUMP)
    (tmp / "run.log.meta.jsonl").write_bytes(b"\n".join(SIDECAR_JUNK + extra) + b"\n")
    code, _, err = _run3(capsys, "replay", str(log), "--out", str(tmp / "o.jsonl"))
    assert code == 0, err
    summary = json.loads(err.strip().splitlines()[-1])
    assert summary["sidecar"]["bad_lines"] >= len(SIDECAR_JUNK)


CANDUMP = "".join(f"({1700000000 + i / 100:.6f}) vcan0 185#{i % 256:02X}00A41F5E20A42C R\n" for i in range(50))
