"""estimator.py's import of the divergence limit, which lives in model.py.

The model's numpy reference (AxisKalman, rts) is bridge/evaluation/kalman.py; this module goes
once estimator.py imports DIVERGED_VAR from model.py (docs/decisions/house-round2.md).
"""

from __future__ import annotations

from .model import DIVERGED_VAR

__all__ = ["DIVERGED_VAR"]
