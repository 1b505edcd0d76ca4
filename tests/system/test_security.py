"""MQTT over TLS with a password file and an ACL, against a private Mosquitto configured here
(certificates generated in the test); a wrong CA or password fails clearly and is retried."""

from __future__ import annotations

import asyncio
import json
import pathlib
import signal
import ssl
import subprocess

import aiomqtt
import pytest

from tests.support import MOSQUITTO, ROOT_USER, Proc, cli, free_port, wait_port, write_config

PASSWORD = "s3cret-Bridge-pw"


def _openssl(*args: str) -> None:
    subprocess.run(["openssl", *args], check=True, capture_output=True)


def _pki(d: pathlib.Path, name: str) -> tuple[pathlib.Path, pathlib.Path, pathlib.Path]:
    ca_key, ca, key, csr, cert = (
        d / f"{name}-{x}" for x in ("ca.key", "ca.pem", "server.key", "server.csr", "server.pem")
    )
    _openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", str(ca_key), "-out", str(ca), "-days", "2",
             "-subj", f"/CN=accelbridge test CA {name}")  # fmt: skip
    _openssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", str(key), "-out", str(csr), "-subj", "/CN=127.0.0.1")
    ext = d / f"{name}-ext.cnf"
    ext.write_text("subjectAltName = IP:127.0.0.1\n")
    _openssl("x509", "-req", "-in", str(csr), "-CA", str(ca), "-CAkey", str(ca_key), "-CAcreateserial",
             "-out", str(cert), "-days", "2", "-extfile", str(ext))  # fmt: skip
    return ca, cert, key


@pytest.fixture
def tls_broker(tmp_path: pathlib.Path):  # type: ignore[no-untyped-def]
    ca, cert, key = _pki(tmp_path, "good")
    passwd = tmp_path / "passwd"
    subprocess.run(["mosquitto_passwd", "-b", "-c", str(passwd), "bridge", PASSWORD], check=True)
    subprocess.run(["mosquitto_passwd", "-b", str(passwd), "reader", "reader-pw"], check=True)
    acl = tmp_path / "acl"
    acl.write_text("user bridge\ntopic readwrite accelbridge/#\n\nuser reader\ntopic read accelbridge/#\n")
    port = free_port()
    conf = tmp_path / "tls.conf"
    conf.write_text(f"listener {port} 127.0.0.1\ncafile {ca}\ncertfile {cert}\nkeyfile {key}\n"
                    f"allow_anonymous false\npassword_file {passwd}\nacl_file {acl}\npersistence false\n{ROOT_USER}")  # fmt: skip
    log = (tmp_path / "mosquitto.log").open("wb")
    proc = subprocess.Popen([MOSQUITTO, "-c", str(conf)], stdout=log, stderr=log)
    try:
        wait_port(port)
        yield port, ca
    finally:
        proc.terminate()
        proc.wait(10)


def _cfg(tmp: pathlib.Path, port: int, ca: pathlib.Path, source: str, password_file: str) -> pathlib.Path:
    return write_config(
        tmp / "bridge.toml",
        f"""
[bridge]
state_dir = "state"
[mqtt]
url = "mqtts://127.0.0.1:{port}"
ca_file = "{ca}"
username = "bridge"
password_file = "{password_file}"
[[sources]]
type = "uart"
port = "{source}"
""",
    )


async def test_tls_password_acl(tmp_path: pathlib.Path, tls_broker: tuple[int, pathlib.Path]) -> None:
    port, ca = tls_broker
    (tmp_path / "pw").write_text(PASSWORD + "\n")
    sim = Proc("sim", "--transport", "uart-tcp", "--wait-client", "--node", "51", "--realtime", "--duration", "5",
               stderr=tmp_path / "sim.err")  # fmt: skip
    ready = sim.event("ready")
    cfg = _cfg(tmp_path, port, ca, ready["url"], str(tmp_path / "pw"))
    context = ssl.create_default_context(cafile=str(ca))
    seen: list[tuple[str, bytes]] = []
    async with aiomqtt.Client(
        "127.0.0.1", port, username="reader", password="reader-pw", tls_context=context
    ) as client:
        await client.subscribe("accelbridge/#", qos=1)
        bridge = Proc("run", "--config", str(cfg), stderr=tmp_path / "bridge.err")
        try:
            try:
                async with asyncio.timeout(8):
                    async for m in client.messages:
                        seen.append((m.topic.value, bytes(m.payload)))  # type: ignore[arg-type]
            except TimeoutError:
                pass
            assert bridge.stop(signal.SIGINT) == 0
        finally:
            bridge.stop()
            sim.stop()
    positions = [json.loads(p) for t, p in seen if t == "accelbridge/51/position"]
    assert len(positions) > 100
    err = (tmp_path / "bridge.err").read_text()
    assert PASSWORD not in err and all(PASSWORD.encode() not in p for _, p in seen)
    # `accelbridge status` reaches the same mqtts:// broker with the bridge's own client arguments
    status = await asyncio.to_thread(cli, "status", "--config", str(cfg), "--json", "--wait", "1")
    assert status.returncode == 0, status.stderr
    result = json.loads(status.stdout)
    assert result["bridge"] == "offline" and result["nodes"]["51"]["state"] == "offline"
    assert PASSWORD not in status.stdout + status.stderr


@pytest.mark.parametrize("fault", ["wrong password", "wrong CA"])
async def test_tls_faults_fail_clearly_and_retry(tmp_path: pathlib.Path, tls_broker: tuple[int, pathlib.Path],
                                                 fault: str) -> None:  # fmt: skip
    port, ca = tls_broker
    (tmp_path / "pw").write_text((PASSWORD if fault == "wrong CA" else "not-the-password") + "\n")
    if fault == "wrong CA":
        ca, _, _ = _pki(tmp_path, "other")
    cfg = _cfg(tmp_path, port, ca, "socket://127.0.0.1:9", str(tmp_path / "pw"))
    bridge = Proc("run", "--config", str(cfg), "--duration", "4", stderr=tmp_path / "bridge.err")
    assert await asyncio.to_thread(bridge.wait, 30) == 0
    err = (tmp_path / "bridge.err").read_text()
    stats = json.loads(err.strip().splitlines()[-1])
    assert stats["mqtt"].get("connects", 0) == 0 and stats["mqtt"]["disconnects"] >= 2  # retried, never connected
    reason = "not authori" if fault == "wrong password" else "certificate verify failed"
    assert reason in err.lower(), err[-1500:]
    assert "Traceback" not in err and "not-the-password" not in err
    status = await asyncio.to_thread(cli, "status", "--config", str(cfg), "--wait", "1")
    assert status.returncode == 2 and status.stderr.count("\n") == 1, status.stderr
    assert reason in status.stderr.lower() and "not-the-password" not in status.stderr
