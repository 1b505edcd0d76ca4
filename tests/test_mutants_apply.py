"""Every mutant of `make mutants` (tools/mutants/*.patch) still applies to the tree: four of
twelve had stopped applying as the code moved on, and nothing said so until someone ran the
(4-minute) mutation check. Applying is checked here in a second; killing stays `make mutants`'."""

from __future__ import annotations

import pathlib
import shutil
import subprocess

import pytest

from tests.support import REPO

PATCHES = sorted((REPO / "tools" / "mutants").glob("*.patch"))


@pytest.mark.skipif(shutil.which("git") is None or not (REPO / ".git").exists(), reason="needs a git checkout")
@pytest.mark.parametrize("patch", PATCHES, ids=lambda p: p.name)
def test_the_mutant_applies(patch: pathlib.Path) -> None:
    done = subprocess.run(["git", "apply", "--check", str(patch)], cwd=REPO, capture_output=True, text=True)
    assert done.returncode == 0, f"{patch.name} no longer applies (regenerate it): {done.stderr.strip()}"
    assert "# test: " in patch.read_text(), f"{patch.name} names no test"


def test_there_are_mutants() -> None:
    assert len(PATCHES) >= 12
