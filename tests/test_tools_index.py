"""tools/README.md names every script in tools/ (a new one is maintained or a record: the index
says which), and names none that is gone."""

from __future__ import annotations

import re

from tests.support import REPO

TOOLS = REPO / "tools"


def _scripts() -> set[str]:
    top = {p.name for p in TOOLS.iterdir() if p.is_file() and p.suffix in (".py", ".sh")}
    return top | {f"mutants/{p.name}" for p in (TOOLS / "mutants").glob("*.sh")}


def _indexed() -> set[str]:
    return set(re.findall(r"^\| `([^`]+)` \|", (TOOLS / "README.md").read_text(), re.MULTILINE))


def test_every_tool_is_in_the_index_and_every_row_is_a_tool() -> None:
    scripts, indexed = _scripts(), _indexed()
    assert scripts - indexed == set(), "tools/README.md: add a row (what it does; maintained or record)"
    assert indexed - scripts == set(), "tools/README.md names scripts that are not in tools/"
