"""What estimator.py needs of the `cython` module when Cython is not installed (a plain
CPython, a wheel installed without the build tools): the module then runs interpreted, and
`cython.compiled` says so. The C types live in estimator.pxd, which only the compiler reads."""

from __future__ import annotations

from typing import Any, Final

compiled: Final = False
longlong: Final = int
double: Final = float


def cast(t: Any, value: Any) -> Any:
    """cython.cast(cython.double, v) interpreted: the Python value of that type."""
    return t(value)
