"""The package a user installs without the repository: an sdist, a wheel built from it, and the
commands run from a fresh virtual environment in a folder with no checkout around it.

The fresh environment gets accelbridge from the wheel only; its dependencies are the test
environment's own site-packages, appended to its path by a .pth line (a path line does not run
that directory's .pth files, so the checkout's editable install stays out of it). Installing
numpy, scipy and matplotlib again would cost about a minute per run.
"""

from __future__ import annotations

import json
import pathlib
import site
import subprocess
import sys
import tarfile
import zipfile

import pytest

from tests.support import PrivateBroker, write_config
from tests.system.package_build import BUILD

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def dists() -> pathlib.Path:
    """The sdist and the wheel of the checkout, built from it (package_build.py: the build starts
    when these tests are collected and runs beside the tests before them)."""
    return BUILD.result()


@pytest.fixture(scope="module")
def venv(dists: pathlib.Path, tmp_path_factory: pytest.TempPathFactory) -> pathlib.Path:
    root = tmp_path_factory.mktemp("venv")
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(root)], check=True, timeout=60)
    (wheel,) = dists.glob("*.whl")
    subprocess.run([sys.executable, "-m", "pip", "--python", str(root / "bin" / "python"), "install", "--quiet",
                    "--no-deps", str(wheel)], check=True, timeout=120)  # fmt: skip
    (target,) = (root / "lib").glob("python3*/site-packages")
    (target / "zz_test_dependencies.pth").write_text("".join(f"{p}\n" for p in site.getsitepackages()))
    return root


def _run(venv: pathlib.Path, cwd: pathlib.Path, *args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(venv / "bin" / args[0]), *args[1:]], capture_output=True, text=True, cwd=cwd,
                          timeout=timeout, env={"PATH": "/usr/bin:/bin"})  # fmt: skip


def test_sdist_carries_what_the_wheel_needs(dists: pathlib.Path) -> None:
    (sdist,) = dists.glob("*.tar.gz")
    names = {n.split("/", 1)[1] for n in tarfile.open(sdist).getnames() if "/" in n}
    assert {"bridge/pipeline/estimator.py", "bridge/pipeline/estimator.pxd", "bridge/estimate.schema.json",
            "protocol/SPEC.md", "protocol/accelbridge.dbc", "protocol/vectors.json", "setup.py"} <= names  # fmt: skip
    (wheel,) = dists.glob("*.whl")
    inside = set(zipfile.ZipFile(wheel).namelist())
    assert {"bridge/estimate.schema.json", "protocol/accelbridge.dbc", "protocol/vectors.json"} <= inside
    assert {f"bridge/sinks/web_page/{n}" for n in ("index.html", "app.js", "style.css")} <= inside  # the live page
    assert {"accelbridge/__init__.py", "accelbridge/py.typed"} <= inside  # `import accelbridge` (the client)
    assert any(n.startswith("bridge/pipeline/estimator.") and n.endswith(".so") for n in inside), (
        "compiled path missing"
    )
    # the pure-Python fallback beside it: the same source, and the shim for a CPython without Cython
    assert {"bridge/pipeline/estimator.py", "bridge/pipeline/_cython_shim.py"} <= inside


FALLBACK = """
import importlib.util, pathlib, sys
sys.modules["cython"] = None  # import cython raises ImportError: a CPython without Cython
import bridge.pipeline.estimator as compiled
from bridge.pipeline.params import FilterParams
path = pathlib.Path(compiled.__file__).with_name("estimator.py")
spec = importlib.util.spec_from_file_location("bridge.pipeline._fallback", path)
est = importlib.util.module_from_spec(spec)
spec.loader.exec_module(est)
print(est.COMPILED, est.cython.__name__.rsplit("_", 1)[-1])
class Counters:
    rewinds = truncated = bad_value = 0
params = FilterParams(qc=10.0, r=(1e-3,) * 3, zupt_var=4e-6, bias_walk2=1e-6, period_s=0.01, window=5,
                      rest_min_samples=10, rest_accel=0.05, var_bound=0.02, smoothing=True, history_steps=100,
                      smooth_steps=8, oversample=8, zero=(512.0,) * 3, counts_per_g=(204.8,) * 3, gravity=(0.0, 0.0, 1.0))
e = est.Estimator(params, node=1, counters=Counters())
e.restart(0.0, params.r)
out = e.step_raw(0, 0, 0.0, 4096.0, 4096.0, 5734.4) + e.step_raw(1, 1, 0.01, 4096.0, 4096.0, 5734.4)
print(len(out))
"""


def test_installed_commands_run_without_the_checkout(venv: pathlib.Path, tmp_path: pathlib.Path) -> None:
    where = _run(venv, tmp_path, "python", "-c", "import bridge, protocol, device_sim\n"
                 "from bridge.pipeline.node import KERNEL_AVAILABLE\n"
                 "print(bridge.__file__, protocol.__file__, device_sim.__file__, KERNEL_AVAILABLE)")  # fmt: skip
    assert where.returncode == 0, where.stderr
    *files, kernel = where.stdout.split()
    assert all(f.startswith(str(venv)) for f in files), files  # the wheel's copy, not the checkout's
    assert kernel == "True"
    # the fallback: the wheel's estimator.py run interpreted where no Cython is importable
    fallback = _run(venv, tmp_path, "python", "-c", FALLBACK)
    assert fallback.returncode == 0, fallback.stderr
    assert fallback.stdout.split() == ["False", "shim", "2"], fallback.stdout
    assert _run(venv, tmp_path, "accelbridge", "--version").stdout.startswith("accelbridge ")

    log = tmp_path / "run.log"
    sim = _run(venv, tmp_path, "accelbridge", "sim", "--transport", "file", "--out", str(log), "--duration", "2")
    assert sim.returncode == 0, sim.stderr
    replay = _run(venv, tmp_path, "accelbridge", "replay", str(log), "--out", str(tmp_path / "est.jsonl"))
    assert replay.returncode == 0, replay.stderr
    estimates = [json.loads(line) for line in (tmp_path / "est.jsonl").read_text().splitlines()]
    assert len(estimates) > 50 and all(e["kind"] in ("filtered", "smoothed") for e in estimates)


def test_installed_demo_streams_to_a_broker(venv: pathlib.Path, tmp_path: pathlib.Path) -> None:
    broker = PrivateBroker(tmp_path)
    broker.start()
    try:
        cfg = write_config(tmp_path / "demo.toml",
                           f'[bridge]\nstate_dir = "state"\n[mqtt]\nurl = "mqtt://127.0.0.1:{broker.port}"\n')  # fmt: skip
        demo = _run(venv, tmp_path, "accelbridge", "demo", "--config", str(cfg), "--duration", "4", "--plain")
    finally:
        broker.stop()
    assert demo.returncode == 0, demo.stderr
    assert "Traceback" not in demo.stderr
    assert "node 1 running" in demo.stdout
    assert "live page: http://127.0.0.1:" in demo.stderr  # served from the wheel's own assets
