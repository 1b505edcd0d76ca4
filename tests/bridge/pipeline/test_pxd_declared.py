"""Every attribute a compiled class assigns is declared in estimator.pxd.

A cdef class has no __dict__, so an undeclared attribute fails at run time in the compiled form
only (AttributeError), or, with a `cdef dict __dict__` to hide it, is read untyped at Python
speed on the per-sample path. Read statically, so the interpreted run checks it too.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

PIPELINE = Path(__file__).resolve().parents[3] / "bridge" / "pipeline"
PXD = (PIPELINE / "estimator.pxd").read_text()
SOURCE = ast.parse((PIPELINE / "estimator.py").read_text())


def _declared(body: str) -> set[str]:
    """The attribute names a cdef class body declares (`cdef [public|readonly] TYPE a, b`)."""
    names: set[str] = set()
    for line in body.splitlines():
        s = line.split("#", 1)[0].strip()
        if not s.startswith("cdef ") or "(" in s:  # a method, not an attribute
            continue
        decl = re.sub(r"^cdef\s+(public\s+|readonly\s+)?", "", s)
        for part in decl.split(","):
            names.add(part.split()[-1])
    return names


CLASSES = {
    m.group(1): _declared(m.group(2))
    for m in re.finditer(r"^cdef class (\w+).*?:\n(.*?)(?=^cdef class |\Z)", PXD, re.S | re.M)
}


def _assigned(cls: ast.ClassDef) -> set[str]:
    return {
        n.attr
        for n in ast.walk(cls)
        if isinstance(n, ast.Attribute)
        and isinstance(n.ctx, ast.Store)
        and isinstance(n.value, ast.Name)
        and n.value.id == "self"
    }


def test_the_pxd_declares_compiled_classes() -> None:
    assert {"Filter", "Tracker", "MotionEstimator"} <= set(CLASSES)


@pytest.mark.parametrize("name", sorted(CLASSES))
def test_every_assigned_attribute_is_declared(name: str) -> None:
    (cls,) = [n for n in SOURCE.body if isinstance(n, ast.ClassDef) and n.name == name]
    assert "__dict__" not in CLASSES[name], f"{name} hides undeclared attributes behind a __dict__"
    missing = sorted(_assigned(cls) - CLASSES[name])
    assert not missing, f"{name} assigns {missing}, which estimator.pxd does not declare"
