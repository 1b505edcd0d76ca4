"""ADC traces: every conversion code a simulated board summed, for the firmware in the loop.

`firmware/sim/fil_harness` feeds these codes to the compiled firmware's ADC in simavr, so the
firmware sees exactly what device_sim's emulation (firmware.py) saw, and their frames can be
compared bit for bit. Format (little-endian): 8 bytes `ABADC\\0\\1\\0`, u32 triple count, then per
conversion triple the x, y, z codes as u16, in conversion order: the 1024 triples of the boot
calibration, then `oversample` triples per sample sent.
"""

from __future__ import annotations

import pathlib
from typing import Final

import numpy as np

from .board import SimBoard

MAGIC: Final = b"ABADC\x00\x01\x00"


def write(path: pathlib.Path, board: SimBoard) -> int:
    """Write `board`'s recorded conversions (it was built with record_adc=True); returns triples."""
    if board.adc_codes is None:
        raise ValueError("the board was not recording its conversions (record_adc=False)")
    codes = np.concatenate(board.adc_codes).astype("<u2") if board.adc_codes else np.zeros((0, 3), "<u2")
    path.write_bytes(MAGIC + len(codes).to_bytes(4, "little") + codes.tobytes())
    return len(codes)


def read(path: pathlib.Path) -> np.ndarray:
    """The (triples, 3) codes of a trace file."""
    data = path.read_bytes()
    if data[:8] != MAGIC:
        raise ValueError(f"{path} is not an ADC trace")
    count = int.from_bytes(data[8:12], "little")
    return np.frombuffer(data, "<u2", count * 3, 12).reshape(count, 3)
