# Stub for the compiled raw-mode estimator (bridge/pipeline/_kernel.c), as node.py uses it.
# Keep it equal to _kernel.c's Core_methods, Core_getset, Core_init's keyword list and the
# module init (Core, STEP_BYTES). Vectors (r, zero, counts_per_g, ...) are any sequence of 3
# floats; g_per_count is 9 floats (row-major 3x3) or None.
from collections.abc import Callable, Sequence
from typing import Final

from typing_extensions import Buffer

from .estimate import Estimate

#: sizeof the C step record that the smoother keeps per sample (node.py sizes the history by it).
STEP_BYTES: Final[int]

class Core:
    def __init__(
        self,
        *,
        estimate: Callable[..., Estimate],
        node: int,
        qc: float,
        r: Sequence[float],
        zupt_var: float,
        bias_walk2: float,
        period_s: float,
        window: int,
        need: int,
        rest_accel: float,
        var_bound: float,
        smoothing: bool,
        history_steps: int,
        zero: Sequence[float],
        counts_per_g: Sequence[float],
        gravity: Sequence[float],
        oversample: int,
        bias: Sequence[float],
        bias_var: Sequence[float],
        g_per_count: Sequence[float] | None,
        smooth_steps: int,
    ) -> None: ...
    def step(self, k: int, seq: int, t: float, sx: float, sy: float, sz: float, /) -> list[Estimate] | None:
        """One RAW_SAMPLE (sums): its Estimates, or None when the filter diverged."""
    def restart(self, pos_var: float, accel_var: Sequence[float], /) -> None: ...
    def fix(self, position: Sequence[float], var: Sequence[float], /) -> bool:
        """An external position measurement; True when the filter diverged."""
    def state(self) -> tuple[bytes, bytes, bytes, bytes]:
        """(x, p, bias, bias_var) as float64 bytes in host order."""
    def set_state(self, x: Buffer, p: Buffer, /) -> None: ...
    def set_history_steps(self, n: int, /) -> None: ...
    def drain(self) -> list[Estimate]: ...
    @property
    def rewinds(self) -> int: ...
    @property
    def bad_values(self) -> int: ...
    @property
    def history(self) -> int: ...
    @property
    def truncated(self) -> int: ...
    @property
    def pending(self) -> int: ...
