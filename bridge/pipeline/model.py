"""The filter model's state layout and its divergence limit: what the live estimator
(estimator.py, node.py) and the numpy reference of the model (bridge/evaluation/kalman.py) share.

Per axis the state is [p, v, a] (position, velocity, acceleration), in that order.
"""

from __future__ import annotations

from typing import Final

P, V, A = 0, 1, 2
#: Any posterior variance above this (m^2, (m/s)^2, (m/s^2)^2) means the filter has diverged.
DIVERGED_VAR: Final = 1e12
