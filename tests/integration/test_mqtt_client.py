"""xrloc's MQTT client against a real mosquitto: TLS with the site's CA, a username and a password
file, refusals that say why, and the supervisor's back-off while the broker is away."""

import asyncio
import os
import shutil
import subprocess

import pytest

from server.bench.broker import Mosquitto, free_port
from server.mqtt import MqttClient, MqttLost, Supervisor, mqtt_settings

OPENSSL = shutil.which("openssl")


def certificates(d):
    """A CA and a server certificate for 127.0.0.1 signed by it (openssl, two days)."""
    run = lambda *a: subprocess.run([OPENSSL, *a], cwd=d, check=True, capture_output=True)  # noqa: E731
    run("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem", "-days", "2",
        "-subj", "/CN=xrloc test CA")
    run("req", "-newkey", "rsa:2048", "-nodes", "-keyout", "srv.key", "-out", "srv.csr", "-subj", "/CN=127.0.0.1")
    with open(os.path.join(d, "san.ext"), "w") as fh:
        fh.write("subjectAltName=IP:127.0.0.1\n")
    run("x509", "-req", "-in", "srv.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial", "-out", "srv.pem",
        "-days", "2", "-extfile", "san.ext")
    return tuple(os.path.join(d, f) for f in ("ca.pem", "srv.pem", "srv.key"))


@pytest.mark.skipif(OPENSSL is None, reason="openssl makes the test certificates")
async def test_tls_and_password_and_refusals(tmp_path):
    d = str(tmp_path)
    ca, cert, key = certificates(d)
    pw = os.path.join(d, "broker-passwords")
    subprocess.run(["mosquitto_passwd", "-b", "-c", pw, "xrloc", "s3cret"], check=True, capture_output=True)
    os.chmod(pw, 0o600)
    (tmp_path / "pw").write_text("s3cret\n")
    (tmp_path / "bad").write_text("guess\n")
    broker = Mosquitto(d, tls=(ca, cert, key), password_file=pw)
    cfg = str(tmp_path / "x.toml")
    url = f"mqtts://127.0.0.1:{broker.port}"
    try:
        good = mqtt_settings({"url": url, "ca_file": "ca.pem", "username": "xrloc", "password_file": "pw"}, cfg, {})
        got = asyncio.Queue()
        sub = MqttClient(good, "sub", on_message=lambda t, p: got.put_nowait((t, p)))
        pub = MqttClient(good, "pub")
        await sub.connect()
        await pub.connect()
        await sub.subscribe([("xrloc/#", 0)])
        await asyncio.sleep(0.2)
        assert pub.publish("xrloc/m/tags/t1/location", b'{"x": 1}')
        pub.flush()
        assert await asyncio.wait_for(got.get(), 5) == ("xrloc/m/tags/t1/location", b'{"x": 1}')
        await pub.disconnect()
        await sub.disconnect()
        # the system's CAs do not know the site's: the certificate is refused
        with pytest.raises(MqttLost, match="certificate verify failed"):
            await MqttClient(mqtt_settings({"url": url, "username": "xrloc", "password_file": "pw"}, cfg, {}),
                             "x").connect()
        # a wrong password: the broker's refusal, named
        with pytest.raises(MqttLost, match="refused"):
            await MqttClient(mqtt_settings({"url": url, "ca_file": "ca.pem", "username": "xrloc",
                                            "password_file": "bad"}, cfg, {}), "y").connect()
    finally:
        broker.stop()


async def test_supervisor_backs_off_while_the_broker_is_away_and_connects_when_it_comes(tmp_path):
    port = free_port()
    s = mqtt_settings({"url": f"mqtt://127.0.0.1:{port}"}, None, {})
    sessions = []

    async def session(client):
        sessions.append(client)
        await client.lost

    sup = Supervisor("test", lambda: MqttClient(s, "sup"), session, base_s=0.05, max_s=0.4, seed=1)
    delays = [sup.delay_s(n) for n in range(1, 9)]
    assert all(0.75 * min(0.05 * 2 ** (n - 1), 0.4) <= d <= 1.25 * min(0.05 * 2 ** (n - 1), 0.4)
               for n, d in zip(range(1, 9), delays))
    task = asyncio.create_task(sup.run())
    try:
        await asyncio.sleep(1.0)
        assert sup.failures >= 3 and sup.connects == 0 and sup.state in ("backoff", "connecting")
        assert "127.0.0.1" in sup.status()["last_error"]
        broker = Mosquitto(str(tmp_path), port)
        try:
            for _ in range(50):
                if sup.state == "connected":
                    break
                await asyncio.sleep(0.05)
            assert sup.state == "connected" and sup.connects == 1 and len(sessions) == 1
            broker.kill()
            for _ in range(50):
                if sup.losses:
                    break
                await asyncio.sleep(0.05)
            assert sup.losses == 1 and sup.state in ("backoff", "connecting")
        finally:
            broker.stop()
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
