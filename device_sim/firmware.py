"""The seed firmware's algorithm (paper section 6, appendix E), in the board's integer arithmetic.

Per sample and axis: average the n conversions (`sum / n`, the listing's `>> 6` for n = 64),
subtract the rest calibration (`sum of 1024 conversions >> 10`), dead band (|a| <= MINNOZERO
counts become 0), trapezoid-like integration after Seifert and Camacho (Freescale AN3397):

    v[k] = v[k-1] + a[k-1] + ((a[k] - a[k-1]) >> 1)
    p[k] = p[k-1] + v[k-1] + ((v[k] - v[k-1]) >> 1)

and the movement-end check (more than ZEROTOSTOP consecutive zero samples on an axis zero its
velocity). Values are 32-bit signed and wrap as the AVR's `long` does; `>>` is arithmetic (what
avr-gcc emits for signed right shifts).

Where the seed listing is buggy, `listing_compatible=True` reproduces it:
- the 64-sample accumulator is never reset, so the "average" grows sample after sample;
- z's calibration sum is never divided by 1024, so z's zero is 1024 times too large;
- `trapezoidIntegral` drops the rectangle term: v[k] = v[k-1] + ((a[k] - a[k-1]) >> 1);
- `cartesianToNMEA` never emits anything. The listing would send nothing at all; the
  simulator still sends the integrator as POSITION/VELOCITY frames so there is something to
  compare, which is the one place where `listing_compatible` is not the listing.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Final

MINNOZERO: Final = 3
ZEROTOSTOP: Final = 25
CALIBRATION_CONVERSIONS: Final = 1024
CALIBRATION_SHIFT: Final = 10


def wrap32(value: int) -> int:
    return ((value + (1 << 31)) & 0xFFFFFFFF) - (1 << 31)


@dataclass
class AxisState:
    a: int = 0
    v: int = 0
    p: int = 0
    zeros: int = 0


@dataclass
class IntegratorOutput:
    position: list[int]
    velocity: list[int]
    movement_end: list[bool]
    wrapped: list[bool]


@dataclass
class Firmware:
    oversample: int = 64
    listing_compatible: bool = False
    zero: list[int] = field(default_factory=lambda: [0, 0, 0])
    calibrated: bool = False
    axes: list[AxisState] = field(default_factory=lambda: [AxisState() for _ in range(3)])
    _accumulator: list[int] = field(default_factory=lambda: [0, 0, 0])

    def calibrate(self, sums_1024: list[int]) -> None:
        """Set the rest reference from the sums of 1024 conversions per axis."""
        zero = [s >> CALIBRATION_SHIFT for s in sums_1024]
        if self.listing_compatible:
            zero[2] = sums_1024[2]  # the listing never divides z's sum
        self.zero = zero
        self.calibrated = True
        self.reset_integrator()
        self._accumulator = [0, 0, 0]

    def reset_integrator(self) -> None:
        self.axes = [AxisState() for _ in range(3)]

    def acceleration(self, sums: list[int]) -> list[int]:
        """Calibrated, dead-banded averaged counts for one sample's sums."""
        out = []
        for i, s in enumerate(sums):
            if self.listing_compatible:
                self._accumulator[i] = wrap32(self._accumulator[i] + s)
                avg = self._accumulator[i] // self.oversample
            else:
                avg = s // self.oversample
            a = wrap32(avg - self.zero[i])
            out.append(0 if -MINNOZERO <= a <= MINNOZERO else a)
        return out

    def step(self, sums: list[int]) -> IntegratorOutput:
        """One sample: integrate and return the new position and velocity per axis."""
        out = IntegratorOutput([0] * 3, [0] * 3, [False] * 3, [False] * 3)
        for i, a1 in enumerate(self.acceleration(sums)):
            st = self.axes[i]
            if self.listing_compatible:
                v_exact = st.v + ((a1 - st.a) >> 1)
            else:
                v_exact = st.v + st.a + ((a1 - st.a) >> 1)
            v1 = wrap32(v_exact)
            p_exact = st.p + st.v + ((v1 - st.v) >> 1)
            p1 = wrap32(p_exact)
            out.wrapped[i] = v1 != v_exact or p1 != p_exact
            st.zeros = st.zeros + 1 if a1 == 0 else 0
            if st.zeros > ZEROTOSTOP:
                v1 = 0
                out.movement_end[i] = True
            st.a, st.v, st.p = a1, v1, p1
            out.position[i], out.velocity[i] = p1, v1
        return out
