"""Per-node pipeline: protocol messages in, estimates out. No I/O except the calibration store.

    units        counts -> g -> m/s^2 (the analog chain), on-board integrator units -> metres
    calibration  rest calibration (zero-g, gravity, noise -> R) and its per-node store
    kalman       per-axis constant-acceleration Kalman filter and RTS smoother
    rest         stationarity detector (zero-velocity updates)
    node         NodePipeline: timing from seq, gaps, reboots, the stages above in order
    estimate     the Estimate record and its JSON payload
"""

from .estimate import Estimate
from .node import NodePipeline, PipelineCounters

__all__ = ["Estimate", "NodePipeline", "PipelineCounters"]
