"""Estimates/s at a subscriber over 10 s while the recording is on a full 256 kB tmpfs (root only).

    .venv/bin/python tools/full_disk_rate.py can .log     # or: uart .asc, can .blf, ...
"""
import asyncio, json, pathlib, subprocess, sys, tempfile, time
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
from tests.support import PrivateBroker, Proc, Collector, bridge_config, socketcand_source, uart_source
from tests.system.test_persistence import fill

async def main(link: str, suffix: str) -> None:
    tmp = pathlib.Path(tempfile.mkdtemp())
    disk = tmp / "disk"; disk.mkdir()
    subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(disk)], check=True)
    try:
        fill(disk)
        broker = PrivateBroker(tmp); broker.start()
        sim = Proc("sim", "--transport", "socketcand" if link == "can" else "uart-tcp", "--wait-client", "--node", "9", "--realtime", "--duration", "40")
        ready = sim.event("ready")
        src = socketcand_source(ready["port"], ready["channel"]) if link == "can" else uart_source(ready["url"])
        cfg = bridge_config(tmp / "b.toml", broker.url, src, mqtt="publish_rate_hz = 1000.0\nstate_interval_s = 1.0\n",
                            tables=f'[record]\npath = "{disk}/rec/bridge{suffix}"\n')
        c, ev = Collector(), asyncio.Event()
        task = asyncio.create_task(c.run(broker.port, ev)); await ev.wait()
        bridge = Proc("run", "--config", str(cfg), stderr=tmp / "bridge.err")
        while not c.estimates():
            await asyncio.sleep(0.05)
            if bridge.proc.poll() is not None: break
        t0, n0 = time.monotonic(), len(c.estimates())
        await asyncio.sleep(10.0)
        n1 = len(c.estimates())
        alive = bridge.proc.poll() is None
        bridge.stop(); sim.stop(); task.cancel(); broker.stop()
        err = (tmp / "bridge.err").read_text()
        print(json.dumps({"link": link, "suffix": suffix, "estimates_per_s": round((n1 - n0) / 10.0, 1),
                          "alive_after_10s": alive, "reconnects_logged": err.count(": connected ("),
                          }))
    finally:
        subprocess.run(["umount", "-l", str(disk)])

asyncio.run(main(sys.argv[1], sys.argv[2]))
