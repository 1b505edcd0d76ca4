"""`python -m bridge.evaluation.gps`: the GPS targets, measured on the simulator.

Every run simulates a board on the stop-and-go walk (device_sim/gps_scenarios.py) at 100 Hz,
sends every frame through the CAN encoder and decoder, and feeds a real Dispatcher (the
bridge's pipelines) and a GeodeticSink, into which the simulated GPS receiver's fixes
(device_sim/gps.py) enter through `apply_gps`, as they do live. Errors are horizontal, in ENU,
against the simulator's truth.

  outage    GPS for `--warm` s, then lost for 10, 30 and 60 s: the error at the end of the outage
            of (bridge) the fused filter, (hold) the last fix before the outage, (accel) the same
            frames with no GPS at all (accelerometers alone, the heading given); and the share of
            epochs in the outages (10 Hz) whose true error is within 2 x h_acc.
  fused     GPS throughout (white noise of --cep plus a bias wandering --bias-walk m per sqrt(min)):
            RMS error of the fused estimate at the fix times vs the raw fixes', after 20 s.
  heading   the heading not configured, a random true heading per seed: the learned heading's
            error, its reported sigma, and the travel when it was learned (>= 20 m).

Prints Markdown tables (docs/accuracy.md, "Other measurements").
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any, Final

import numpy as np

from device_sim import gps as sim_gps
from device_sim import gps_scenarios
from device_sim.board import SimBoard, Timing
from device_sim.sensor import profile
from protocol import decode_can, encode_can

from .. import config as config_mod
from ..gps.sink import GeodeticSink
from ..pipeline import EstimateKind
from .harness import evaluation_dispatcher, six_position_calibration

EPOCH: Final = 1_700_000_000.0
NODE: Final = 1
ORIGIN: Final = (48.137154, 11.576124, 519.0)
OUTAGES: Final = (10.0, 30.0, 60.0)
RECORD_EVERY: Final = 10  # samples: 10 Hz of the 100 Hz stream is recorded
SENSOR: dict[str, Any] = {"sensor": None, "six": False, "origin_sd": None}  # --set; --calibration; --origin-sd


@dataclass
class Trace:
    t: list[float] = field(default_factory=list)  # board time
    enu: list[np.ndarray] = field(default_factory=list)
    h_acc: list[float] = field(default_factory=list)
    fixes: list[tuple[float, np.ndarray, np.ndarray]] = field(default_factory=list)  # (t, fix enu, true enu)
    heading: tuple[float, float] | None = None
    heading_travel_m: float | None = None
    outcomes: dict[str, int] = field(default_factory=dict)

    def at(self, t: float) -> tuple[np.ndarray, float]:
        i = int(np.searchsorted(np.array(self.t), t - 1e-9))
        i = min(i, len(self.t) - 1)
        return self.enu[i], self.h_acc[i]


def _wire(frames: Iterable[tuple[float, Any]]) -> Iterable[tuple[float, Any]]:
    for t, msg in frames:
        can_id, data = encode_can(msg)
        yield t, decode_can(can_id, data)


def run(seed: int, duration: float, gps_cfg: sim_gps.GpsConfig | None, *, heading_known: bool,
        true_heading: float = 0.0, rx_cfg: sim_gps.GpsConfig | None = None) -> tuple[Trace, sim_gps.GpsReceiver]:  # fmt: skip
    """One walk; `gps_cfg` None: no fixes enter (accelerometers alone)."""
    sc = gps_scenarios.walk(seed, duration)
    sensor = SENSOR["sensor"] or profile("datasheet")
    board = SimBoard(node=NODE, scenario=sc, sensor=sensor, timing=Timing(10000, 8), seed=seed)
    frames = list(_wire(board.advance(duration)))
    rx_config = gps_cfg or rx_cfg or sim_gps.GpsConfig(origin=ORIGIN, heading_deg=true_heading)
    receiver = sim_gps.GpsReceiver(sc, rx_config, seed=seed)
    fixes = receiver.until(duration) if gps_cfg is not None else []
    table: dict[str, Any] = {"lat": ORIGIN[0], "lon": ORIGIN[1], "height": ORIGIN[2], "tcp": ""}
    if SENSOR["origin_sd"] is not None:
        table["origin_sd_m"] = SENSOR["origin_sd"]
    if heading_known:
        table["heading_deg"] = true_heading
    cfg = config_mod.parse({"nodes": {str(NODE): {"geodetic": table}}})
    six = None
    if SENSOR["six"]:  # `accelbridge calibrate`'s fit on a tumble of the same device (bridge/evaluation/harness.py)
        six = six_position_calibration(cfg, sensor, Timing(10000, 8), seed)
    dispatcher = evaluation_dispatcher(cfg, NODE, six_position=six)
    assert cfg.geodetic is not None  # the table above gives the node a frame
    sink = GeodeticSink(cfg.geodetic, pipelines=dispatcher.pipelines, publish=None, base="eval")
    node = sink.nodes[NODE]
    trace = Trace()
    k = 0
    for t, event in frames:
        while k < len(fixes) and fixes[k].t <= t:
            f = fixes[k]
            k += 1
            out = sink.apply_gps(NODE, f.lat_deg, f.lon_deg, f.alt_m, f.sd_enu)
            trace.outcomes[out] = trace.outcomes.get(out, 0) + 1
            trace.fixes.append((f.t, node.origin.to_enu(f.lat_deg, f.lon_deg, f.alt_m), f.true_enu))
            if out == "heading_learned" and node.heading_deg is not None:
                trace.heading = (node.heading_deg, node.heading_sd_deg or 0.0)
                trace.heading_travel_m = node.heading.travel_m
        for est in dispatcher.feed(EPOCH + t, event):
            sink(est)
            if est.kind == EstimateKind.FILTERED and est.seq % RECORD_EVERY == 0 and node.rotation is not None:
                g, _ = sink.geodetic(node, est, node.rotation)
                trace.t.append(est.t - EPOCH)
                trace.enu.append(np.array(g["enu"]))
                trace.h_acc.append(g["h_acc"])
    return trace, receiver


def _h(v: np.ndarray) -> float:
    return float(math.hypot(float(v[0]), float(v[1])))


def outage_table(seeds: int, warm: float, gps_cfg: sim_gps.GpsConfig) -> list[dict[str, Any]]:
    rows = []
    for length in OUTAGES:
        bridge, hold, accel, inside, total = [], [], [], 0, 0
        for seed in range(seeds):
            cfg = sim_gps.GpsConfig(**{**gps_cfg.__dict__, "outages": ((warm, length + 1.0),)})
            dur = warm + length + 0.5
            tr, rx = run(seed, dur, cfg, heading_known=True, true_heading=cfg.heading_deg)
            alone, _ = run(seed, dur, None, heading_known=True, true_heading=cfg.heading_deg, rx_cfg=cfg)
            end = warm + length
            truth = rx.true_enu(np.array([end]))[0]
            est, _ = tr.at(end)
            bridge.append(_h(est - truth))
            last = [f for f in tr.fixes if f[0] < warm][-1]
            hold.append(_h(last[1] - truth))
            est_a, _ = alone.at(end)
            accel.append(_h(est_a - truth))
            ts = np.array(tr.t)
            for i in np.nonzero((ts >= warm) & (ts <= end))[0]:
                true_i = rx.true_enu(np.array([ts[i]]))[0]
                total += 1
                inside += _h(tr.enu[i] - true_i) <= 2 * tr.h_acc[i]
        rows.append({"outage_s": length, "bridge": float(np.mean(bridge)), "hold": float(np.mean(hold)),
                     "accel": float(np.mean(accel)), "bridge_max": float(np.max(bridge)),
                     "hold_over_bridge": float(np.mean(hold) / np.mean(bridge)), "within_2h_acc": inside / total})  # fmt: skip
    return rows


def fused_table(seeds: int, duration: float, gps_cfg: sim_gps.GpsConfig) -> dict[str, Any]:
    fused_rms, raw_rms = [], []
    for seed in range(seeds):
        tr, _ = run(seed, duration, gps_cfg, heading_known=True, true_heading=gps_cfg.heading_deg)
        fe, re = [], []
        for t, fix_enu, true in tr.fixes:
            if t < 20.0:
                continue
            est, _ = tr.at(t)
            fe.append(_h(est - true) ** 2)
            re.append(_h(fix_enu - true) ** 2)
        fused_rms.append(math.sqrt(np.mean(fe)))
        raw_rms.append(math.sqrt(np.mean(re)))
    return {"fused_rms": float(np.mean(fused_rms)), "raw_rms": float(np.mean(raw_rms)),
            "ratio": float(np.mean(raw_rms) / np.mean(fused_rms)),
            "ratio_min": float(np.min(np.array(raw_rms) / np.array(fused_rms)))}  # fmt: skip


def heading_table(seeds: int, gps_cfg: sim_gps.GpsConfig) -> list[dict[str, Any]]:
    rows = []
    for seed in range(seeds):
        true = float(np.random.default_rng([seed, 77]).uniform(0, 360))
        cfg = sim_gps.GpsConfig(**{**gps_cfg.__dict__, "heading_deg": true})
        tr, _ = run(seed, 60.0, cfg, heading_known=False, true_heading=true)
        if tr.heading is None:
            rows.append({"seed": seed, "true": true, "learned": None})
            continue
        err = (tr.heading[0] - true + 180.0) % 360.0 - 180.0
        rows.append({"seed": seed, "true": true, "learned": tr.heading[0], "error": err, "sd": tr.heading[1],
                     "travel_m": tr.heading_travel_m})  # fmt: skip
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bridge.evaluation.gps", description=__doc__.split("\n")[0])
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--rate", type=float, default=5.0, help="GPS fixes per second")
    p.add_argument("--cep", type=float, default=2.5)
    p.add_argument("--bias-walk", type=float, default=0.5, help="m per sqrt(min)")
    p.add_argument("--warm", type=float, default=60.0, help="seconds of GPS before an outage")
    p.add_argument("--only", choices=("outage", "fused", "heading"), action="append")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="override a field of the datasheet sensor profile (as in accelbridge sim)",
    )
    p.add_argument(
        "--origin-sd",
        type=float,
        default=None,
        metavar="M",
        help="the geodetic origin's origin_sd_m (default: the bridge's, 3 m; the simulated origin is exact)",
    )
    p.add_argument(
        "--calibration",
        choices=("rest", "six-position"),
        default="rest",
        help="six-position: first `accelbridge calibrate`'s fit on a simulated tumble of the same device",
    )
    args = p.parse_args(argv)
    SENSOR["six"] = args.calibration == "six-position"
    if args.origin_sd is not None and not 0 < args.origin_sd <= 1e4:
        print("bridge.evaluation.gps: --origin-sd must be > 0 and <= 10000 (metres)", file=sys.stderr)
        return 2
    SENSOR["origin_sd"] = args.origin_sd
    if args.set:
        from device_sim.cli import sensor_config

        from ..errors import UsageError

        try:
            SENSOR["sensor"] = sensor_config("datasheet", args.set)
        except UsageError as exc:
            print(f"bridge.evaluation.gps: {exc}", file=sys.stderr)
            return 2
    if args.seeds < 1 or not 0 < args.rate <= 10 or args.cep <= 0 or args.warm < 20:
        print("bridge.evaluation.gps: --seeds >= 1, 0 < --rate <= 10, --cep > 0, --warm >= 20", file=sys.stderr)
        return 2
    cfg = sim_gps.GpsConfig(rate_hz=args.rate, cep_m=args.cep, bias_walk_m_per_min=args.bias_walk, origin=ORIGIN,
                            heading_deg=35.0)  # fmt: skip
    only = set(args.only or ("outage", "fused", "heading"))
    print(f"GPS {args.rate:g} Hz, CEP {args.cep:g} m, bias walk {args.bias_walk:g} m/sqrt(min), {args.seeds} seeds, "
          f"walk at 100 Hz (datasheet sensor{' with ' + ', '.join(args.set) if args.set else ''}), "
          f"{args.calibration} calibration\n")  # fmt: skip
    if "outage" in only:
        print("| outage (s) | bridge (m) | hold last fix (m) | accelerometers alone (m) | hold / bridge | "
              "true error within 2 h_acc |\n|---|---|---|---|---|---|")  # fmt: skip
        for r in outage_table(args.seeds, args.warm, cfg):
            print(f"| {r['outage_s']:g} | {r['bridge']:.2f} (max {r['bridge_max']:.2f}) | {r['hold']:.2f} | "
                  f"{r['accel']:.2f} | {r['hold_over_bridge']:.1f}x | {100 * r['within_2h_acc']:.0f} % |")  # fmt: skip
        print()
    if "fused" in only:
        f = fused_table(args.seeds, 120.0, cfg)
        print(f"fused RMS {f['fused_rms']:.2f} m, raw fixes RMS {f['raw_rms']:.2f} m: {f['ratio']:.2f}x better "
              f"(worst seed {f['ratio_min']:.2f}x)\n")  # fmt: skip
    if "heading" in only:
        rows = heading_table(args.seeds, cfg)
        print("| seed | true (deg) | learned (deg) | error (deg) | reported sd (deg) | within 2 sd | travel (m) |\n"
              "|---|---|---|---|---|---|---|")  # fmt: skip
        for r in rows:
            if r["learned"] is None:
                print(f"| {r['seed']} | {r['true']:.1f} | not learned | | | | |")
                continue
            print(f"| {r['seed']} | {r['true']:.1f} | {r['learned']:.1f} | {r['error']:+.2f} | {r['sd']:.2f} | "
                  f"{'yes' if abs(r['error']) <= 2 * r['sd'] else 'no'} | {r['travel_m']:.1f} |")  # fmt: skip
        ok = sum(1 for r in rows if r["learned"] is not None and abs(r["error"]) <= 5.0)
        print(f"\nwithin 5 degrees: {ok} of {len(rows)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
