"""A GPS receiver model: fixes of a scenario's truth in WGS84, with the errors of a real one.

- `rate_hz` fixes per second (1-10), at whole multiples of the period of board time.
- Horizontal white noise of a settable CEP (the radius holding half the fixes: for a circular
  Gaussian CEP = sigma * sqrt(2 ln 2), sigma per axis); vertical `vertical_factor` times worse.
- A bias that wanders: a random walk per axis whose sd grows by `bias_walk_m_per_min` per
  sqrt(minute) (vertical: times `vertical_factor`).
- Outages: (start s, length s) windows of board time without fixes (a tunnel).
- Its accuracy is reported truthfully (GST sigmas of the white noise; the bias is not known to
  the receiver, as in a real one).
- NMEA out (GGA quality 1, RMC mode A, GST) on a TCP server or a pty, for `accelbridge sim`.

Where the scenario is: `origin` (WGS84) is where the board rests at t = 0 and `heading_deg`
the heading of the board's x axis then; truth (in the calibration frame: board axes at t = 0)
is rotated into ENU with the board's tilt at t = 0 and that heading (bridge.gps.frames).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import os
import time
import tty
from dataclasses import dataclass, field
from typing import Any, Final

import numpy as np
import pynmea2

from . import geodesy, gps_scenarios
from .errors import UsageError
from .scenarios import Scenario
from .sensor import G0

gps_scenarios.register()

CEP_PER_SIGMA: Final = math.sqrt(2 * math.log(2))  # 1.1774


@dataclass(frozen=True)
class GpsConfig:
    rate_hz: float = 5.0
    cep_m: float = 2.5
    vertical_factor: float = 1.7
    bias_walk_m_per_min: float = 0.5
    outages: tuple[tuple[float, float], ...] = ()
    origin: tuple[float, float, float] = (48.137154, 11.576124, 519.0)
    heading_deg: float = 0.0

    def __post_init__(self) -> None:
        if not 0 < self.rate_hz <= 10:
            raise ValueError("GPS rate must be > 0 and <= 10 Hz")
        if self.cep_m < 0 or self.bias_walk_m_per_min < 0 or self.vertical_factor <= 0:
            raise ValueError("GPS CEP and bias walk must be >= 0, the vertical factor > 0")

    @property
    def sigma_m(self) -> float:
        return self.cep_m / CEP_PER_SIGMA


@dataclass(frozen=True, slots=True)
class GpsSample:
    t: float  # board time, s
    lat_deg: float
    lon_deg: float
    alt_m: float  # ellipsoidal
    sd_enu: tuple[float, float, float]
    true_enu: np.ndarray = field(repr=False)


class GpsReceiver:
    def __init__(self, scenario: Scenario, config: GpsConfig, seed: int = 0) -> None:
        self.scenario, self.config = scenario, config
        self.origin = geodesy.Origin(*config.origin)
        gravity = scenario.specific_force(np.zeros(1))[0] / G0
        self.rotation = geodesy.board_to_enu(gravity, config.heading_deg)
        self._rng = np.random.default_rng([seed, 15])
        self._bias = np.zeros(3)
        self._t_bias = 0.0
        self._k = 0

    def in_outage(self, t: float) -> bool:
        return any(start <= t < start + length for start, length in self.config.outages)

    def true_enu(self, t: np.ndarray) -> np.ndarray:
        pos, _, _ = self.scenario.truth(np.atleast_1d(np.asarray(t, float)))
        return pos @ self.rotation.T  # type: ignore[no-any-return]

    def until(self, t_end: float) -> list[GpsSample]:
        """The fixes due up to board time `t_end` (not yet returned), outages skipped."""
        cfg = self.config
        out = []
        while (t := self._k / cfg.rate_hz) <= t_end:
            self._k += 1
            dt = t - self._t_bias
            self._t_bias = t
            walk = cfg.bias_walk_m_per_min * math.sqrt(max(0.0, dt) / 60.0)
            self._bias += self._rng.normal(0.0, walk, 3) * np.array([1.0, 1.0, cfg.vertical_factor])
            noise = self._rng.normal(0.0, cfg.sigma_m, 3) * np.array([1.0, 1.0, cfg.vertical_factor])
            if self.in_outage(t):
                continue
            true = self.true_enu(np.array([t]))[0]
            lat, lon, alt = self.origin.to_geodetic(true + self._bias + noise)
            sd = (cfg.sigma_m, cfg.sigma_m, cfg.sigma_m * cfg.vertical_factor)
            out.append(GpsSample(t, lat, lon, alt, sd, true))
        return out


def _angle(value: float, digits: int, hemis: str) -> tuple[str, str]:
    units = round(abs(value) * 60e7)
    deg, rest = divmod(units, 60 * 10**7)
    minutes, frac = divmod(rest, 10**7)
    return f"{deg:0{digits}d}{minutes:02d}.{frac:07d}", hemis[0] if value >= 0 else hemis[1]


def sentences(sample: GpsSample, epoch: float) -> bytes:
    """GGA (quality 1, geoid separation 0: the altitude is ellipsoidal), GST and RMC of a fix."""
    centis = round((epoch + sample.t) * 100)
    st = time.gmtime(centis // 100)
    hms = f"{st.tm_hour:02d}{st.tm_min:02d}{st.tm_sec:02d}.{centis % 100:02d}"
    lat, ns = _angle(sample.lat_deg, 2, "NS")
    lon, ew = _angle(sample.lon_deg, 3, "EW")
    sd_e, sd_n, sd_u = sample.sd_enu
    parts = [
        pynmea2.GGA(
            "GP", "GGA", (hms, lat, ns, lon, ew, "1", "10", "1.0", f"{sample.alt_m:.3f}", "M", "0.000", "M", "", "")
        ),
        pynmea2.GST(
            "GP",
            "GST",
            (
                hms,
                "",
                f"{max(sd_e, sd_n):.3f}",
                f"{min(sd_e, sd_n):.3f}",
                "0.0",
                f"{sd_n:.3f}",
                f"{sd_e:.3f}",
                f"{sd_u:.3f}",
            ),
        ),
        pynmea2.RMC(
            "GP",
            "RMC",
            (hms, "A", lat, ns, lon, ew, "", "", f"{st.tm_mday:02d}{st.tm_mon:02d}{st.tm_year % 100:02d}", "", "", "A"),
        ),
    ]
    return "".join(f"{p}\r\n" for p in parts).encode("ascii")


# --- `accelbridge sim --gps ...` -----------------------------------------------------------------


def add_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("GPS receiver: NMEA of the first node's truth")
    g.add_argument("--gps", type=float, metavar="HZ", help="fixes per second, 1-10 (default: no GPS)")
    g.add_argument("--gps-cep", type=float, default=2.5, metavar="M", help="horizontal CEP of the white noise")
    g.add_argument("--gps-bias-walk", type=float, default=0.5, metavar="M", help="bias random walk, m per sqrt(min)")
    g.add_argument("--gps-origin", default="48.137154,11.576124,519.0", metavar="LAT,LON,H",
                   help="WGS84 position of the board at t = 0 (ellipsoidal height)")  # fmt: skip
    g.add_argument("--gps-heading", type=float, default=0.0, metavar="DEG", help="the board's x axis from north")
    g.add_argument("--gps-outage", action="append", default=[], metavar="START:LENGTH",
                   help="seconds of board time without fixes (repeat; --scenario tunnel: 25:10, 50:30, 95:60)")  # fmt: skip
    g.add_argument("--gps-port", type=int, default=0, help="NMEA TCP port on --host (default: any free)")
    g.add_argument("--gps-pty", action="store_true", help="NMEA on a pty instead of TCP")


def config_from_args(args: argparse.Namespace) -> GpsConfig | None:

    if args.gps is None:
        return None
    try:
        lat, lon, h = (float(v) for v in args.gps_origin.split(","))
        outages = tuple((float(a), float(b)) for a, b in (o.split(":") for o in args.gps_outage))
        if not outages and getattr(args, "scenario", None) == "tunnel":
            outages = gps_scenarios.TUNNEL_OUTAGES  # the tunnel's own: GPS lost for 10, 30 and 60 s
    except ValueError:
        raise UsageError("--gps-origin is LAT,LON,H and --gps-outage START:LENGTH (numbers)") from None
    if not (-90 <= lat <= 90 and -180 <= lon <= 180) or any(length <= 0 for _, length in outages):
        raise UsageError("--gps-origin out of range, or an outage of length <= 0")
    try:
        return GpsConfig(rate_hz=args.gps, cep_m=args.gps_cep, bias_walk_m_per_min=args.gps_bias_walk,
                         outages=outages, origin=(lat, lon, h), heading_deg=args.gps_heading)  # fmt: skip
    except ValueError as exc:
        raise UsageError(f"--gps: {exc}") from None


class NmeaOut:
    """The receiver's NMEA: a TCP server (every client gets everything) or a pty."""

    def __init__(self, *, host: str, port: int, pty: bool) -> None:
        self.host, self.port, self.pty = host, port, pty
        self._clients: set[asyncio.StreamWriter] = set()
        self._server: asyncio.Server | None = None
        self._fds: tuple[int, int] | None = None
        self.sent = 0

    async def start(self) -> dict[str, Any]:
        if self.pty:
            master, slave = os.openpty()
            tty.setraw(slave)
            os.set_blocking(master, False)
            self._fds = (master, slave)
            return {"gps_device": os.ttyname(slave)}

        async def client(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            self._clients.add(writer)
            with contextlib.suppress(ConnectionError, OSError):
                while await reader.read(1024):
                    pass
            self._clients.discard(writer)
            writer.close()

        self._server = await asyncio.start_server(client, self.host, self.port)
        self.port = int(self._server.sockets[0].getsockname()[1])
        return {"gps_port": self.port}

    def write(self, data: bytes) -> None:
        self.sent += 1
        if self._fds is not None:
            with contextlib.suppress(OSError):
                os.write(self._fds[0], data)
        for w in list(self._clients):
            if w.transport.get_write_buffer_size() > 65536:
                self._clients.discard(w)
                w.close()
            else:
                w.write(data)

    async def close(self) -> None:
        if self._server is not None:
            self._server.close()
        for w in list(self._clients):
            w.close()
        if self._fds is not None:
            for fd in self._fds:
                with contextlib.suppress(OSError):
                    os.close(fd)


async def run_receiver(receiver: GpsReceiver, out: NmeaOut, *, epoch: float, stop: asyncio.Event) -> None:
    """Real time: each fix is sent when its board time comes (board time 0 is `epoch`)."""
    while not stop.is_set():
        now = time.time() - epoch
        for sample in receiver.until(now):
            out.write(sentences(sample, epoch))
        await asyncio.sleep(0.02)


class SimGps:
    """`accelbridge sim --gps`: the receiver over the first board's scenario, in real time."""

    def __init__(self, receiver: GpsReceiver, out: NmeaOut) -> None:
        self.receiver, self.out = receiver, out
        self.task: asyncio.Task[None] | None = None

    async def close(self) -> None:
        if self.task is not None:
            self.task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self.task
        await self.out.close()


async def start_sim(args: argparse.Namespace, board: Any, stop: asyncio.Event) -> SimGps | None:
    """Start the GPS of `--gps` (None without): prints {"event": "gps_ready", ...}. Fixes the run's
    epoch (args.start_time) now, so that the boards' sample times and the fixes share one clock."""
    import json

    cfg = config_from_args(args)
    if cfg is None:
        return None
    if args.start_time is None:
        args.start_time = time.time()
    out = NmeaOut(host=args.host, port=args.gps_port, pty=args.gps_pty)
    try:
        info = await out.start()
    except OSError as exc:
        raise UsageError(f"--gps-port {args.gps_port}: {exc.strerror or exc}") from None
    sim = SimGps(GpsReceiver(board.scenario, cfg, seed=args.seed), out)
    print(json.dumps({"event": "gps_ready", "rate_hz": cfg.rate_hz, "origin": list(cfg.origin),
                      "heading_deg": cfg.heading_deg, **info}), flush=True)  # fmt: skip
    sim.task = asyncio.get_running_loop().create_task(
        run_receiver(sim.receiver, out, epoch=args.start_time, stop=stop), name="gps"
    )
    return sim
