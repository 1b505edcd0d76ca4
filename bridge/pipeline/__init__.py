"""Per-node pipeline: protocol messages in, estimates out. No I/O except the calibration store.

units        counts -> g -> m/s^2 (the analog chain), on-board integrator units -> metres
calibration  rest calibration (zero-g, gravity, noise -> R; MeanWander, its motion test) and its
             per-node store
params       FilterParams: what the estimator is told, computed once per node and period
estimator    the estimator: filter, rest detectors (the moving window; the rest policy), ZUPTs, bias, rewind, smoother (Cython
             pure-Python mode: compiled by setup.py, or run interpreted)
model        the model's state layout (P, V, A) and divergence limit, shared with the reference
rest         RestDetector (estimator.py's) for offline use
node         NodePipeline: lifecycle, timing from seq, gaps, reboots, calibration, position-mode
             frames, and the estimator
estimate     the Estimate record (EstimateKind) and its JSON payload
six_position the six-position fit (`accelbridge calibrate`)
policy       the rest policy's settings (ZuptConfig) and the presets
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from .estimate import Estimate, EstimateKind

if TYPE_CHECKING:
    from .node import NodePipeline, PipelineCounters

__all__ = ["Estimate", "EstimateKind", "NodePipeline", "PipelineCounters"]


def __getattr__(name: str) -> Any:
    """NodePipeline and PipelineCounters on first use: the estimate record alone (what the client
    library, `accelbridge watch` and `cmd` need) does not load numpy and the estimator."""
    if name in ("NodePipeline", "PipelineCounters"):
        from . import node

        return getattr(node, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["Estimate", "EstimateKind", "NodePipeline", "PipelineCounters"]
