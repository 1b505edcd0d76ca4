"""Pointers that resolve, and no history in the code (beside test_layers.py, read from the source).

Two checks over the repository's own text:
- no `issue N` reference in protocol/, bridge/, device_sim/ (their config files included), the
  tests, benchmarks and tools, pyproject.toml or the firmware's C sources: the why stays in the
  comment, the history goes to docs/decisions/ and CHANGELOG.md;
- every repository path named in code, in the docs (README.md, docs/; not docs/journal/ nor
  CHANGELOG.md, which record paths that were removed) and in config comments exists. A path is a
  token that starts with a top-level directory of the repo (`tests/bridge/`, `docs/x.md`), or
  names a file with a source extension (`node.py`, `pipeline/zupt.py`, `SPEC.md`); URLs,
  absolute paths and runtime files (`state.json`) are not pointers. A path with a top-level
  prefix must exist from the root; a shorter one must be the tail of some file of the repo. A
  path under ../shared/ is checked only where that folder is present. Dotted names of our
  packages (`bridge.core.service`, `bridge.pipeline.node.NodePipeline`) must name a module, or
  a name a module defines.
"""

from __future__ import annotations

import fnmatch
import importlib.util
import pathlib
import re
import subprocess

import pytest

REPO = pathlib.Path(__file__).resolve().parent.parent
SHARED = REPO.parent / "shared"
PACKAGES = ("protocol", "bridge", "device_sim")
#: directories that are not the repository's content (environments, caches, build output)
NOT_CONTENT = {".git", ".venv", "build", "dist", "__pycache__", ".mypy_cache", ".ruff_cache", ".pytest_cache"}
TOP_DIRS = ("protocol", "bridge", "device_sim", "tests", "docs", "tools", "benchmarks", "firmware", "config")
#: extensions of files that live in the repo; `.json`, `.csv`, `.log`, `.cfg` are left out, since
#: most names with them in the text are files a user or a run makes, or attributes (`self.cfg`)
SOURCE_EXT = ("py", "pyx", "pxd", "pyi", "md", "c", "h", "toml", "sh", "dbc", "patch", "yml")
#: a bare name (no `/`) is a pointer only with one of these: `bridge.toml`, `protocol.dbc` and
#: `x.sh` in the text are a user's config file, a module, a temporary script
BARE_EXT = ("py", "pyx", "pxd", "pyi", "md", "c", "h", "patch")

ISSUE_REF = re.compile(r"\bissues?\s+#?\d+", re.IGNORECASE)
URL = re.compile(r"[a-z][a-z0-9+.-]*://\S+", re.IGNORECASE)
_SEG = r"[A-Za-z0-9_*][\w*.-]*"
#: a path: not preceded by a word character, `/`, `.` or `-` (so not the tail of an absolute path)
PATH = re.compile(
    rf"(?<![\w/.\-])((?:\.\./shared/)?(?:(?:{'|'.join(TOP_DIRS)})/(?:{_SEG}/)*{_SEG}/?"
    rf"|(?:{_SEG}/)*{_SEG}\.(?:{'|'.join(SOURCE_EXT)})))(?![\w/])"
)
DOTTED = re.compile(rf"(?<![\w./-])((?:{'|'.join(PACKAGES)})(?:\.[A-Za-z_][A-Za-z0-9_]*)+)(?![\w(/-])")


def _files() -> list[str]:
    """The repository's files: git's list where there is one, new files included (so build
    output and environments, which git ignores, are not content)."""
    try:
        listed = subprocess.run(
            ["git", "ls-files", "--cached", "--others", "--exclude-standard"],
            cwd=REPO,
            capture_output=True,
            text=True,
            check=True,
        )
        return sorted(f for f in listed.stdout.splitlines() if (REPO / f).is_file())
    except (OSError, subprocess.CalledProcessError):
        pass
    found = []
    for path in REPO.rglob("*"):
        rel = path.relative_to(REPO)
        if NOT_CONTENT.isdisjoint(rel.parts) and not rel.parts[0].endswith(".egg-info") and path.is_file():
            found.append(rel.as_posix())
    return sorted(found)


FILES = _files()
DIRS = {"/".join(f.split("/")[:i]) for f in FILES for i in range(1, f.count("/") + 1)}


def _is_pointer(token: str) -> bool:
    name = token.rstrip(".").rsplit("/", 1)[-1]
    if "/build/" in token or token.startswith("build/"):
        return False  # build output, made by make
    if "/" not in token.rstrip("/"):
        return name.rsplit(".", 1)[-1] in BARE_EXT
    # a top-level path without an extension is a directory only when it ends in `/`: `bridge/stats`
    # is an MQTT topic, `firmware/sim/fil_harness` a built binary
    return token.endswith("/") or "." in name


def _resolves(token: str, files: list[str] = FILES, dirs: set[str] = DIRS, here: str = "") -> bool:
    token = token.rstrip("/.")
    if token.startswith("../shared/"):
        return not SHARED.is_dir() or bool(list(SHARED.glob(token.removeprefix("../shared/"))))
    everything = [*files, *dirs]
    if token.split("/")[0] in TOP_DIRS:
        near = [f"{here}/{token}"] if here else []
        return any(fnmatch.fnmatchcase(f, t) for t in [token, *near] for f in everything)
    top = token.split("/")[0]
    if (
        "/" in token
        and top.isidentifier()
        and (spec := importlib.util.find_spec(top))
        and spec.submodule_search_locations
    ):
        # a dependency's source (can/io/asc.py): where its package is installed
        return any(any(pathlib.Path(p).parent.glob(token)) for p in spec.submodule_search_locations)
    return any(fnmatch.fnmatchcase(f, token) or fnmatch.fnmatchcase(f, "*/" + token) for f in everything)


def _dotted_resolves(name: str) -> bool:
    parts = name.split(".")
    if len(parts) < 3 or not _module_or_package(parts[:2]) or parts[2].startswith("_"):
        # `bridge.toml`, `bridge.state_dir`, `bridge.proc`: a file, a config key, a variable; a
        # private third part is made at run time (the interpreted estimator's module)
        return True
    for cut in range(len(parts), 0, -1):
        base = REPO.joinpath(*parts[:cut])
        module = base.with_suffix(".py") if base.with_suffix(".py").is_file() else base / "__init__.py"
        if module.is_file():
            rest = parts[cut:]
            if not rest:
                return True
            # a name the module defines or imports (a class, function, constant), maybe one attribute of it
            return len(rest) <= 2 and re.search(rf"\b{re.escape(rest[0])}\b", module.read_text()) is not None
    return False


def _module_or_package(parts: list[str]) -> bool:
    base = REPO.joinpath(*parts)
    return base.with_suffix(".py").is_file() or (base / "__init__.py").is_file()


#: a name followed by this is the record of a file that is gone, not a pointer
REMOVED = re.compile(r"\s*`?\s*\((?:removed|deleted)\b")


def dead_pointers(
    text: str, files: list[str] = FILES, dirs: set[str] = DIRS, *, here: str = "", dotted: bool = True
) -> list[str]:
    """The paths (and, with `dotted`, our dotted names) in `text` that name nothing in the
    repository; `here` is the directory of the file the text is from."""
    text = URL.sub(" ", text)
    text = re.sub(r"#\s*include\s*<[^>]*>", " ", text)  # the compiler's and the toolchain's headers
    dead = [
        m.group(1)
        for m in PATH.finditer(text)
        if _is_pointer(m.group(1)) and not REMOVED.match(text, m.end()) and not _resolves(m.group(1), files, dirs, here)
    ]
    if dotted:
        dead += [m for m in DOTTED.findall(text) if not _dotted_resolves(m)]
    return dead


def issue_refs(text: str) -> list[str]:
    return ISSUE_REF.findall(text)


def _comment_lines(text: str) -> str:
    return "\n".join(line.split("#", 1)[1] for line in text.splitlines() if "#" in line)


def _code() -> list[str]:
    return [
        f
        for f in FILES
        if (f.split("/")[0] in PACKAGES and f.endswith((".py", ".pxd", ".toml")))
        or (f.split("/")[0] in ("tests", "benchmarks", "tools") and f.endswith((".py", ".sh")))
        or (f.startswith("firmware/") and f.endswith((".c", ".h")))
        or f == "pyproject.toml"
    ]


def _pointer_sources() -> list[str]:
    code = [f for f in FILES if f.endswith((".py", ".pyx", ".pxd", ".c", ".h", ".sh")) or f.endswith("Makefile")]
    docs = ["README.md", *(f for f in FILES if f.startswith("docs/") and f.endswith(".md"))]
    docs = [f for f in docs if not f.startswith("docs/journal/")]
    docs += [f for f in FILES if f.endswith("README.md") and f not in docs]
    config = [f for f in FILES if f.endswith((".toml", ".yml", ".cfg")) or f in ("Dockerfile", ".gitignore")]
    return sorted((set(code) | set(docs) | set(config)) - {"tests/test_pointers.py", "CHANGELOG.md"})


@pytest.mark.parametrize("rel", [f for f in _code() if f != "tests/test_pointers.py"])  # its own examples
def test_no_issue_reference_in_code(rel: str) -> None:
    found = issue_refs((REPO / rel).read_text())
    assert not found, f"{rel} names {found}: say why in the comment, put the history in docs/journal/"


@pytest.mark.parametrize("rel", _pointer_sources())
def test_every_path_named_exists(rel: str) -> None:
    text = (REPO / rel).read_text()
    if not rel.endswith((".py", ".pyx", ".pxd", ".c", ".h", ".md")):
        text = _comment_lines(text)
    # tests write temporary files and fake modules by name: only their repository paths count
    dead = dead_pointers(text, here=str(pathlib.PurePosixPath(rel).parent), dotted=not rel.startswith("tests/"))
    if rel.startswith("tests/"):
        dead = [d for d in dead if "/" in d]
    assert not dead, f"{rel} names what is not in the repository: {dead}"


#: a Markdown file followed by the title of one of its sections: `docs/x.md, "Title"`
SECTION = re.compile(r'((?:\.\./shared/)?[\w./-]+\.md)`?,\s+"([^"]+)"')


def dead_sections(text: str, root: pathlib.Path = REPO) -> list[tuple[str, str]]:
    """(file, title) for each `file.md, "Title"` in `text` whose file has no heading that starts
    with the title (white space folded)."""
    dead = []
    for m in SECTION.finditer(text):
        target, title = m.group(1), " ".join(m.group(2).split())
        path = root / target
        if not path.is_file():
            continue  # the path check above reports it
        headings = [
            " ".join(line.lstrip("#").split()) for line in path.read_text().splitlines() if line.startswith("#")
        ]
        if not any(h.startswith(title) for h in headings):
            dead.append((target, title))
    return dead


@pytest.mark.parametrize("rel", _pointer_sources())
def test_every_section_named_exists(rel: str) -> None:
    dead = [d for d in dead_sections((REPO / rel).read_text())]
    assert not dead, f"{rel} names sections that are not there: {dead}"


# The checks themselves, on small strings against a small tree, so that they can fail.
TREE = ["bridge/pipeline/node.py", "docs/decisions.md", "tests/test_layers.py", "protocol/SPEC.md"]
TREE_DIRS = {"bridge", "bridge/pipeline", "docs", "tests", "protocol"}


@pytest.mark.parametrize(
    ("text", "dead"),
    [
        ("see docs/estimator.md for the choice", ["docs/estimator.md"]),
        ("tests/pipeline/test_kalman.py holds this", ["tests/pipeline/test_kalman.py"]),
        ("the host tests (firmware/host/test_core.c)", ["firmware/host/test_core.c"]),
        ("house style: STYLE.md", ["STYLE.md"]),
        ("pipeline/zupt.py, as node.py says", ["pipeline/zupt.py"]),
        ("docs/decisions.md, node.py, pipeline/node.py, bridge/pipeline/ and protocol/SPEC.md", []),
        ("tests/test_*.py and docs/*.md", []),
        ("https://example.org/docs/estimator.md and /etc/accelbridge/x.toml", []),
        ("writes state.json and out/estimates.jsonl; numpy.linalg is not ours", []),
        ("the topic <base>/bridge/stats, `bridge/stats`, firmware/build/x.elf and #include <avr/io.h>", []),
        ("python-can's can/io/asc.py; can/io/nosuch.py", ["can/io/nosuch.py"]),
        ("a C copy (_kernel.c (removed)) and one that is not: _gone.c", ["_gone.c"]),
    ],
)
def test_path_check_catches_a_dead_path(text: str, dead: list[str]) -> None:
    assert dead_pointers(text, TREE, TREE_DIRS) == dead


def test_dotted_check_catches_a_module_that_moved() -> None:
    assert dead_pointers("bridge.pipeline.node.NodePipeline and bridge.core.service", TREE, TREE_DIRS) == []
    assert dead_pointers("see bridge.pipeline.nodes and bridge.pipeline.node.NoSuchThing", TREE, TREE_DIRS) == [
        "bridge.pipeline.nodes",
        "bridge.pipeline.node.NoSuchThing",
    ]
    # a key or a variable of the same spelling is not a pointer
    assert dead_pointers("bridge.state_dir, bridge.proc.pid", TREE, TREE_DIRS) == []


def test_section_check_catches_a_section_that_moved(tmp_path: pathlib.Path) -> None:
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs/a.md").write_text("# A\n\n## Smoother memory is bounded\n")
    text = 'see docs/a.md, "Smoother memory" and `docs/a.md`, "Pipeline\n  input"; docs/none.md, "X"'
    assert dead_sections(text, tmp_path) == [("docs/a.md", "Pipeline input")]


def test_issue_check_catches_a_reference() -> None:
    assert issue_refs("the published std (issue 14's honest std); see issues 12") == ["issue 14", "issues 12"]
    assert issue_refs("an issue with the tissue 3 is not one") == []
