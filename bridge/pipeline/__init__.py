"""Per-node pipeline: protocol messages in, estimates out. No I/O except the calibration store.

    units        counts -> g -> m/s^2 (the analog chain), on-board integrator units -> metres
    calibration  rest calibration (zero-g, gravity, noise -> R) and its per-node store
    kalman       per-axis constant-acceleration Kalman filter and RTS smoother
    rest         stationarity detector (zero-velocity updates)
    node         NodePipeline: timing from seq, gaps, reboots, the stages above in order
    estimate     the Estimate record (EstimateKind) and its JSON payload
    six_position the six-position fit (`accelbridge calibrate`)
    zupt         the rest detector for real pauses (issue 14; offline so far)
"""

from .estimate import Estimate, EstimateKind
from .node import NodePipeline, PipelineCounters

__all__ = ["Estimate", "EstimateKind", "NodePipeline", "PipelineCounters"]
