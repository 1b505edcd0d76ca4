"""The sdist and the wheel that tests/system/test_package.py installs, built in a subprocess of
their own that starts as soon as those tests are collected (tests/conftest.py).

The build is a compile: Cython, then the C compiler over a 5 MB file (about 35 s of one core
on a quiet machine), while the suite before test_package.py mostly waits on real-time
simulators and brokers. Started at collection, it runs beside them on the other core; the
`dists` fixture waits for it (or starts it, if the hook did not).
"""

from __future__ import annotations

import pathlib
import shutil
import subprocess
import sys
import tempfile
from typing import Final

from tests.support import REPO

BUILD_TIMEOUT_S: Final = 240.0  # from the fixture's first wait (was the test's own bound)


class DistBuild:
    """`python -m build` of the checkout into a temporary folder; its log beside the dists."""

    def __init__(self) -> None:
        self.out: pathlib.Path | None = None
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self) -> None:
        if self.proc is not None:
            return
        self.out = pathlib.Path(tempfile.mkdtemp(prefix="accelbridge-dists-"))
        # --no-isolation: the build requirements come from the test environment (build checks that
        # pyproject.toml's [build-system] requires are met there) instead of a fresh download per
        # run, which took 55 s on a quiet machine and 145 s on a loaded one. The isolated build a
        # user's `pip install` does is what `make venv` runs on every fresh machine.
        # No --sdist/--wheel: build makes the sdist, then the wheel from the sdist (with both flags it
        # would build both from the checkout), so that a file the sdist lacks fails the wheel.
        with (self.out / "build.log").open("wb") as log:  # a file, not a pipe nobody reads meanwhile
            self.proc = subprocess.Popen([sys.executable, "-m", "build", "--no-isolation", "--outdir",
                                          str(self.out / "dist"), str(REPO)],
                                         stdout=log, stderr=subprocess.STDOUT, cwd=REPO)  # fmt: skip

    def result(self) -> pathlib.Path:
        """The folder with the sdist and the wheel, once the build has ended (it must succeed)."""
        self.start()
        assert self.proc is not None and self.out is not None
        code = self.proc.wait(BUILD_TIMEOUT_S)
        assert code == 0, (self.out / "build.log").read_text()[-4000:]
        return self.out / "dist"

    def close(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(30)
        if self.out is not None:
            shutil.rmtree(self.out, ignore_errors=True)


BUILD: Final = DistBuild()
