"""Only the compiled part of the build; everything else is in pyproject.toml.

bridge/pipeline/_kernel.c is the raw-mode estimator in C. It is optional: without a compiler
the install still succeeds and node.py runs the same estimator in Python (slower). Under CI
(CI set in the environment) it is required: a compile error fails the install there instead of
installing cleanly and leaving tests/bridge/test_kernel.py with nothing to compare.
-ffp-contract=off keeps the compiler from fusing multiply-adds, so the C and the Python paths
round alike.
"""

import os

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "bridge.pipeline._kernel",
            ["bridge/pipeline/_kernel.c"],
            extra_compile_args=["-O2", "-ffp-contract=off", "-Wall", "-Wextra", "-Wno-missing-field-initializers"],
            optional=not os.environ.get("CI"),
        )
    ]
)
