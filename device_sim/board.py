"""One simulated board: scenario -> sensor -> ADC -> firmware -> protocol messages, with truth.

The board keeps its own clock (seconds since the start of the run). `advance(until_s)` returns
every frame whose emission time is at most `until_s`, so a transport can pace it in real time
or run it as fast as it can; `handle(command)` obeys a COMMAND as the firmware would.

Timing: sample k's conversions start at its window start and take `n * triple_s` (x, y, z
staggered by a third of a triple); the sample is sent at the end of its period. Truth for a
sample is taken at the mean time of its conversions: that is the instant the averaged sample
describes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

import numpy as np

from protocol import Axis, Command, IntegratorFlag, Message, Mode, Opcode, Position, RawSample, Status, StatusFlag
from protocol import Velocity as VelocityMsg

from .firmware import CALIBRATION_CONVERSIONS, Firmware
from .scenarios import Scenario
from .sensor import ADC_MAX, Device, SensorConfig

SEED_TRIPLE_S: Final = 842.5e-6  # 3 x 3370 cycles at 4 MHz... per the seed: 842.5 us per x,y,z
STATUS_INTERVAL_S: Final = 1.0
CHUNK_SAMPLES: Final = 256  # samples simulated per numpy batch


@dataclass(frozen=True, slots=True)
class Timing:
    period_us: int
    oversample: int

    @classmethod
    def seed(cls, oversample: int = 64) -> Timing:
        return cls(round(oversample * SEED_TRIPLE_S * 1e6), oversample)

    @property
    def triple_s(self) -> float:
        """Time per x,y,z conversion triple: the seed's 842.5 us, squeezed if the period is shorter."""
        return min(SEED_TRIPLE_S, self.period_us * 1e-6 / self.oversample)


_P3 = tuple[float, float, float]
_Truth = tuple[float, _P3, _P3, _P3]  # t, position, velocity, acceleration


@dataclass(slots=True)
class _Chunk:
    """CHUNK_SAMPLES samples simulated at once: per sample the three sums (Python ints), whether
    a conversion clipped, the truth instant, the codes; the truth itself only once asked for."""

    sums: list[list[int]]
    saturated: list[bool]
    t_truth: np.ndarray
    codes: np.ndarray
    truth: list[_Truth] | None = None


@dataclass(frozen=True, slots=True)
class TruthRow:
    node: int
    seq: int
    t: float  # run seconds, at the mean conversion time
    position: tuple[float, float, float]
    velocity: tuple[float, float, float]
    acceleration: tuple[float, float, float]


class SimBoard:
    def __init__(
        self,
        *,
        node: int,
        scenario: Scenario,
        sensor: SensorConfig,
        timing: Timing,
        mode: Mode = Mode.RAW,
        seed: int = 0,
        listing_compatible: bool = False,
        streaming: bool = True,
        temperature: tuple[float, float] = (25.0, 0.0),  # start degC, ramp degC per minute
        record_adc: bool = False,
        keep_truth: bool = True,
    ) -> None:
        self.node = node
        self.scenario = scenario
        self.timing = timing
        self.mode = mode
        self.streaming = streaming and mode is not Mode.IDLE
        self._temp = temperature
        rng_device = np.random.default_rng([seed, node, 1])
        self._rng = np.random.default_rng([seed, node, 2])
        self.device = Device.draw(sensor, rng_device)
        self.firmware = Firmware(oversample=timing.oversample, listing_compatible=listing_compatible)
        self.truth: list[TruthRow] = []
        #: false: no truth rows at all (the runner without a truth file): their trajectory and rows
        #: cost more than a sample's simulation
        self.keep_truth = keep_truth
        self.samples_sent = 0
        # record_adc: every conversion code the firmware summed, (triples, 3) arrays in order
        # (calibrations and sent samples only), for firmware-in-the-loop traces (adc_trace.py)
        self.adc_codes: list[np.ndarray] | None = [] if record_adc else None
        self.frames_sent = 0
        self._seq = 0
        self._booted = True
        self._saturated = False
        self._overflow = False
        self._next_window = 0.0  # start of the next sample's conversions
        self._next_status = 0.0
        self._pending: list[tuple[float, Message]] = []
        self._chunk: _Chunk | None = None
        self._chunk_pos = 0
        self._calibrate(at_s=-CALIBRATION_CONVERSIONS * self.timing.triple_s)
        self._queue_status(0.0)

    # --- physics ---------------------------------------------------------------------------

    def _temperature(self, t: np.ndarray) -> np.ndarray:
        start, ramp_per_min = self._temp
        temperature: np.ndarray = start + ramp_per_min * np.clip(t, 0, None) / 60.0
        return temperature

    def _codes(self, times: np.ndarray) -> np.ndarray:
        """ADC codes for conversion instants `times` (..., 3): axis j is converted at [..., j]."""
        force = self.scenario.specific_force(times.reshape(-1)).reshape(*times.shape, 3)
        extra = self.device.config.sample_noise_g * np.sqrt(self.timing.oversample)
        volts = self.device.voltages(force, self._temperature(times), self._rng, extra)  # (..., 3, 3)
        # the whole vector is modelled at each instant (cross-axis terms need it); keep axis j at instant j
        return self.device.adc(np.diagonal(volts, axis1=-2, axis2=-1))

    def _calibrate(self, at_s: float) -> None:
        n = CALIBRATION_CONVERSIONS
        triple = self.timing.triple_s
        base = at_s + np.arange(n) * triple
        times = base[:, None] + np.arange(3) * triple / 3
        codes = self._codes(times)
        if self.adc_codes is not None:
            self.adc_codes.append(codes)
        self.firmware.calibrate([int(s) for s in codes.sum(axis=0)])

    def _simulate_chunk(self) -> None:
        n, period = self.timing.oversample, self.timing.period_us * 1e-6
        triple = self.timing.triple_s
        windows = self._next_window + np.arange(CHUNK_SAMPLES) * period
        conv = windows[:, None] + np.arange(n)[None, :] * triple  # (S, n)
        times = conv[..., None] + np.arange(3) * triple / 3  # (S, n, 3)
        codes = self._codes(times)
        sums = codes.sum(axis=1)
        saturated = np.any((codes == 0) | (codes == ADC_MAX), axis=(1, 2))
        t_truth = times.reshape(CHUNK_SAMPLES, -1).mean(axis=1)
        self._chunk = _Chunk(sums.tolist(), saturated.tolist(), t_truth, codes)
        self._chunk_pos = 0

    def _truth_rows(self, chunk: _Chunk) -> list[_Truth]:
        """The chunk's truth (t, p, v, a) per sample, made when first asked for."""
        if chunk.truth is None:
            p, v, a = self.scenario.truth(chunk.t_truth)
            chunk.truth = [(t, (px, py, pz), (vx, vy, vz), (ax, ay, az)) for t, (px, py, pz), (vx, vy, vz), (ax, ay, az)
                           in zip(chunk.t_truth.tolist(), p.tolist(), v.tolist(), a.tolist(), strict=True)]  # fmt: skip
        return chunk.truth

    # --- the firmware's main loop ----------------------------------------------------------

    def next_time(self) -> float:
        """Emission time of the next frame the board will send."""
        if self._pending:
            return self._pending[0][0]
        candidates = [self._next_status]
        if self.streaming:
            candidates.append(self._next_window + self.timing.period_us * 1e-6)
        return min(candidates)

    def advance(self, until_s: float) -> list[tuple[float, Message]]:
        out: list[tuple[float, Message]] = []
        period = self.timing.period_us * 1e-6
        while True:
            if self._pending and self._pending[0][0] <= until_s:
                out.append(self._pending.pop(0))
                continue
            emit = self._next_window + period
            if self.streaming and emit <= until_s and emit <= self._next_status:
                out += [(emit, m) for m in self._sample()]
                continue
            if self._next_status <= until_s:
                self._queue_status(self._next_status)
                continue
            break
        self.frames_sent += len(out)
        return out

    def _sample(self) -> list[Message]:
        if self._chunk is None or self._chunk_pos >= CHUNK_SAMPLES:
            self._simulate_chunk()
        chunk = self._chunk
        assert chunk is not None
        i = self._chunk_pos
        if self.adc_codes is not None:
            self.adc_codes.append(chunk.codes[i])
        self._chunk_pos += 1
        self._next_window += self.timing.period_us * 1e-6
        s: list[int] = chunk.sums[i]
        if chunk.saturated[i]:
            self._saturated = True
        seq = self._seq
        self._seq = (seq + 1) & 0xFFFF
        self.samples_sent += 1
        if self.keep_truth:
            t, p, v, a = self._truth_rows(chunk)[i]
            self.truth.append(TruthRow(self.node, seq, t, p, v, a))
        if self.mode is Mode.RAW:
            if self.firmware.listing_compatible:  # (the listing's accumulator runs in raw mode too; else no state)
                self.firmware.acceleration(s)
            return [RawSample(self.node, seq, *s)]
        step = self.firmware.step(s)
        msgs: list[Message] = []
        for axis in Axis:
            flags = IntegratorFlag.WRAPPED if step.wrapped[axis] else IntegratorFlag(0)
            self._overflow |= step.wrapped[axis]
            msgs.append(Position(self.node, seq, axis, flags, step.position[axis]))
        for axis in Axis:
            flags = IntegratorFlag.MOVEMENT_END if step.movement_end[axis] else IntegratorFlag(0)
            msgs.append(VelocityMsg(self.node, seq, axis, flags, step.velocity[axis]))
        return msgs

    def status(self) -> Status:
        flags = StatusFlag(0)
        if self.firmware.calibrated:
            flags |= StatusFlag.CALIBRATED
        if self.streaming:
            flags |= StatusFlag.STREAMING
        if self.firmware.listing_compatible:
            flags |= StatusFlag.LISTING_COMPATIBLE
        if self._booted:
            flags |= StatusFlag.BOOTED
        if self._saturated:
            flags |= StatusFlag.SATURATED
        if self._overflow:
            flags |= StatusFlag.OVERFLOW
        return Status(self.node, 1, self.mode, self.timing.oversample, flags, self.timing.period_us)

    def _queue_status(self, at_s: float) -> None:
        self._pending.append((at_s, self.status()))
        self._pending.sort(key=lambda item: item[0])
        self._booted = self._saturated = self._overflow = False
        self._next_status = at_s + STATUS_INTERVAL_S

    # --- commands --------------------------------------------------------------------------

    def handle(self, cmd: Command, now_s: float) -> None:
        """Obey a COMMAND received at run time `now_s`; replies are queued as frames."""
        if cmd.node not in (0, self.node):
            return
        restart_window = False
        if cmd.opcode is Opcode.START:
            self.streaming = self.mode is not Mode.IDLE
            restart_window = True
        elif cmd.opcode is Opcode.STOP:
            self.streaming = False
        elif cmd.opcode is Opcode.SET_MODE:
            self.mode = Mode(cmd.arg)
            self.streaming = self.streaming and self.mode is not Mode.IDLE
            self.firmware.reset_integrator()
        elif cmd.opcode is Opcode.SET_PERIOD:
            self.timing = Timing(cmd.arg, self.timing.oversample)
            restart_window = True
        elif cmd.opcode is Opcode.SET_OVERSAMPLE:
            self.timing = Timing(self.timing.period_us, cmd.arg)
            self.firmware.oversample = cmd.arg
            restart_window = True
        elif cmd.opcode is Opcode.CALIBRATE:
            self._calibrate(at_s=now_s)
            now_s += CALIBRATION_CONVERSIONS * self.timing.triple_s
            self._seq = 0
            self._booted = True
            restart_window = True
        elif cmd.opcode is Opcode.RESET_INTEGRATOR:
            self.firmware.reset_integrator()
        if restart_window or not self.streaming:
            self._chunk = None  # precomputed sums belong to the old timing
            self._next_window = now_s
        self._queue_status(now_s)
