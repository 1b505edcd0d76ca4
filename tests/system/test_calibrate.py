"""Six-position calibration against the simulator's tumble: sensitivity errors of up to 10 %
come down below 0.3 %, and the cross-axis terms of the fitted matrix come within 0.1 % of the
device's. Non-linearity is off here: the datasheet's 0.3 % of full scale bends the
response at +-1 g by 0.58 %, which a per-axis offset and gain cannot tell from sensitivity."""

from __future__ import annotations

import json
import pathlib

import numpy as np
import pytest

from device_sim import scenarios
from device_sim.board import SimBoard, Timing
from device_sim.sensor import profile
from tests.support import Proc, cli, write_config


@pytest.mark.slow
def test_six_position_calibration_from_a_tumble(tmp_path: pathlib.Path) -> None:
    node, seed = 9, 4
    sim = Proc("sim", "--transport", "uart-tcp", "--wait-client", "--node", str(node), "--seed", str(seed),
               "--scenario", "tumble", "--realtime", "--set", "nonlinearity_fs=0", stderr=tmp_path / "sim.err")  # fmt: skip
    try:
        ready = sim.event("ready")
        cfg = write_config(
            tmp_path / "bridge.toml",
            f"""
[bridge]
state_dir = "state"
[mqtt]
enabled = false
[[sources]]
type = "uart"
port = "{ready["url"]}"
""",
        )
        result = cli("calibrate", "--config", str(cfg), "--node", str(node), "--hold", "1.5", "--timeout", "60")
    finally:
        sim.stop()
    assert result.returncode == 0, result.stderr
    assert result.stderr.count("captured") == 6
    out = json.loads(result.stdout)
    # the same device the simulator drew for this node and seed
    board = SimBoard(node=node, scenario=scenarios.get("tumble"), sensor=profile("datasheet").with_overrides({"nonlinearity_fs": 0}),
                     timing=Timing(10000, 8), seed=seed)  # fmt: skip
    true_cpg = board.device.counts_per_g()
    nominal_error = np.abs(true_cpg / 204.8 - 1)
    fitted_error = np.abs(np.array(out["counts_per_g"]) / true_cpg - 1)
    assert nominal_error.max() > 0.01  # the draw was off nominal to begin with
    assert fitted_error.max() < 0.003, (fitted_error, nominal_error)
    stored = json.loads((tmp_path / "state" / f"node-{node}.six_position.json").read_text())
    assert stored["source"] == "six_position"
    # the whole matrix: the device's gain, cross-axis coupling and mounting rotation
    true_s = np.diag(true_cpg) @ board.device.coupling @ board.device.mount
    fitted_s = np.linalg.inv(np.array(stored["g_per_count"]).reshape(3, 3))
    off = ~np.eye(3, dtype=bool)
    true_cross = (true_s / np.diag(true_s))[off]  # column j scaled by its own gain
    fitted_cross = (fitted_s / np.diag(fitted_s))[off]
    assert np.abs(true_cross).max() > 0.005  # the draw couples the axes by more than 0.5 %
    assert np.abs(fitted_cross - true_cross).max() < 0.001, (fitted_cross, true_cross)
    assert np.allclose(np.array(out["cross_axis_pct"])[off], 100 * fitted_cross, atol=0.01)


def test_calibrate_times_out_cleanly(tmp_path: pathlib.Path) -> None:
    cfg = write_config(tmp_path / "bridge.toml", '[mqtt]\nenabled = false\n[[sources]]\ntype = "uart"\n'
                       'port = "socket://127.0.0.1:9"\n')  # fmt: skip
    result = cli("calibrate", "--config", str(cfg), "--node", "3", "--timeout", "1")
    assert result.returncode == 2 and "timed out" in result.stderr and "Traceback" not in result.stderr
