"""Zenoh over TLS with mutual authentication and access control (issue 5), with the sample
configurations of docs/ (``zenoh-tls-robot.json5``, ``zenoh-tls-service.json5``) as they are,
only their certificate directory and addresses replaced.

A throwaway CA and certificates are made with the ``openssl`` command (docs/security.md gives
the same commands). sim_robot and the service are started with ``--zenoh-config``; the robot's
odometry reaches the service (it drives a mission) and an observer holding the service's
certificate, all over ``tls/127.0.0.1:PORT``. Refused: a plain TCP peer, a peer without a client
certificate, a certificate from another CA, and a certificate of the right CA whose name the
access control does not list (it sees no odometry and cannot move the robot); keys outside
``khepera/**`` do not pass.
"""

from __future__ import annotations

import contextlib
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
import zenoh

from hal.zenoh_config import make_config
from tests.procs import (
    ROOT,
    SIM_READY,
    JsonCollector,
    free_port,
    managed_process,
    query_json,
)
from tests.test_service_support import (
    OPEN_MAP,
    START,
    start_service,
    wait_connected,
    wait_terminal,
)

pytestmark = [pytest.mark.integration, pytest.mark.timeout(90)]

DOC_DIR = "/etc/khepera-nav/tls/"


def _openssl(*args: str, cwd: Path) -> None:
    out = subprocess.run(["openssl", *args], check=False, cwd=cwd, capture_output=True, text=True, timeout=30)
    assert out.returncode == 0, out.stderr


def make_pki(d: Path) -> Path:
    """``ca.pem`` and, signed by it, ``robot``, ``service`` and ``intruder`` (``.pem`` + ``.key``,
    CN ``khepera-<name>``, subjectAltName 127.0.0.1); ``rogue-ca.pem`` and ``rogue.pem`` (CN
    khepera-service, signed by the rogue CA)."""
    assert shutil.which("openssl"), "the openssl command is needed"
    d.mkdir(parents=True, exist_ok=True)
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    for ca in ("ca", "rogue-ca"):
        _openssl("req", "-x509", *ec, "-days", "2", "-subj", f"/CN=khepera-{ca}", "-keyout", f"{ca}.key",
                 "-out", f"{ca}.pem", cwd=d)
    (d / "leaf.ext").write_text("subjectAltName=IP:127.0.0.1,DNS:localhost\nbasicConstraints=CA:FALSE\n"
                                "keyUsage=digitalSignature\nextendedKeyUsage=serverAuth,clientAuth\n")
    for name, cn, ca in (("robot", "khepera-robot", "ca"), ("service", "khepera-service", "ca"),
                         ("intruder", "khepera-intruder", "ca"), ("rogue", "khepera-service", "rogue-ca")):
        _openssl("req", *ec, "-subj", f"/CN={cn}", "-keyout", f"{name}.key", "-out", f"{name}.csr", cwd=d)
        _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}.key", "-CAcreateserial",
                 "-days", "2", "-extfile", "leaf.ext", "-out", f"{name}.pem", cwd=d)
    return d


def config_from_doc(sample: str, out: Path, pki: Path, robot_port: int, service_port: int,
                    cert: str | None = None, ca: str = "ca") -> Path:
    """The docs/ sample ``sample`` with the certificate directory and the endpoints of this test
    (and optionally another certificate ``cert`` or CA)."""
    text = (ROOT / "docs" / sample).read_text()
    text = text.replace("192.168.1.2:7447", f"127.0.0.1:{robot_port}").replace("127.0.0.1:7448",
                                                                               f"127.0.0.1:{service_port}")
    if cert is not None:
        text = text.replace("robot.pem", f"{cert}.pem").replace("robot.key", f"{cert}.key")
        text = text.replace("service.pem", f"{cert}.pem").replace("service.key", f"{cert}.key")
    text = text.replace("ca.pem", f"{ca}.pem").replace(DOC_DIR, str(pki) + "/")
    assert DOC_DIR not in text
    out.write_text(text)
    return out


def _peer(conf_file: Path, connect: list[str] | None = None, drop_client_cert: bool = False) -> zenoh.Session:
    conf = make_config(connect=connect or [], config_file=str(conf_file))
    conf.insert_json5("listen/endpoints", "[]")
    if drop_client_cert:
        for key in ("connect_certificate", "connect_private_key"):
            conf.insert_json5(f"transport/link/tls/{key}", "null")
    return zenoh.open(conf)


def _odom_count(session: zenoh.Session, seconds: float = 1.0) -> int:
    with JsonCollector(session, "khepera/odom") as odom:
        time.sleep(seconds)
        return len(odom.samples)


def test_sim_robot_and_service_over_mutual_tls_with_access_control(tmp_path):
    pki = make_pki(tmp_path / "pki")
    robot_port, service_port, http = free_port(), free_port(), free_port()
    robot_conf = config_from_doc("zenoh-tls-robot.json5", tmp_path / "robot.json5", pki, robot_port, service_port)
    service_conf = config_from_doc("zenoh-tls-service.json5", tmp_path / "service.json5", pki, robot_port, service_port)
    tls_robot = f"tls/127.0.0.1:{robot_port}"
    sim_cmd = [sys.executable, "-m", "sim_robot", "--zenoh-config", str(robot_conf), "--pose", ",".join(map(str, START))]
    with contextlib.ExitStack() as es:
        sim = es.enter_context(managed_process(sim_cmd, SIM_READY, 15.0))
        assert f"listen {tls_robot}" in sim.stdout_lines[0]
        _, url, _ = es.enter_context(start_service(str(tmp_path / "tls.db"), [tls_robot],
                                                   ["--zenoh-config", str(service_conf)], http_port=http,
                                                   zenoh_port=service_port, zenoh_scheme="tls"))
        client = es.enter_context(httpx.Client(base_url=url, timeout=10))
        robot = wait_connected(client)
        assert robot["backend"]["alive"] and robot["odometry"]["age_s"] < 0.3
        # an observer with the service's certificate gets the odometry over TLS, from either side
        observer = es.enter_context(contextlib.closing(_peer(service_conf, [tls_robot])))
        assert _odom_count(observer) >= 30
        # the service drives the robot over TLS
        query_json(observer, "khepera/sim/pose", json.dumps({"x": START[0], "y": START[1], "theta": START[2]}))
        r = client.post("/missions", json={"map": OPEN_MAP, "goal": [700, 600], "speed_mm_s": 400})
        assert r.status_code == 201, r.text
        assert wait_terminal(client, r.json()["id"], 30)["state"] == "succeeded"
        truth = query_json(observer, "khepera/sim/pose")
        assert abs(truth["x"] - 700) < 25 and abs(truth["y"] - 600) < 25

        # refused: plain TCP on the TLS port
        with contextlib.closing(zenoh.open(make_config(connect=[f"tcp/127.0.0.1:{robot_port}"]))) as plain:
            assert _odom_count(plain, 0.7) == 0
        # refused: TLS without a client certificate (mutual TLS), or one from another CA
        with contextlib.closing(_peer(service_conf, [tls_robot], drop_client_cert=True)) as anon:
            assert _odom_count(anon, 0.7) == 0
        rogue_conf = config_from_doc("zenoh-tls-service.json5", tmp_path / "rogue.json5", pki, robot_port,
                                     service_port, cert="rogue", ca="ca")
        with contextlib.closing(_peer(rogue_conf, [tls_robot])) as rogue:
            assert _odom_count(rogue, 0.7) == 0
        # refused by the access control: a certificate of the right CA, a name not listed
        intruder_conf = config_from_doc("zenoh-tls-service.json5", tmp_path / "intruder.json5", pki, robot_port,
                                        service_port, cert="intruder")
        with contextlib.closing(_peer(intruder_conf, [tls_robot])) as intruder:
            assert intruder.info.peers_zid(), "the TLS link itself is up"
            assert _odom_count(intruder, 0.7) == 0
            before = query_json(observer, "khepera/sim/pose")
            pub = intruder.declare_publisher("khepera/cmd/wheels")
            for seq in range(15):
                pub.put(json.dumps({"stamp": time.time(), "seq": seq, "vl": 300.0, "vr": 300.0}))
                time.sleep(0.02)
            time.sleep(0.2)
            after = query_json(observer, "khepera/sim/pose")
            assert abs(after["x"] - before["x"]) < 0.01 and abs(after["y"] - before["y"]) < 0.01, (before, after)
            with pytest.raises(RuntimeError):
                query_json(intruder, "khepera/sim/pose", timeout=0.7)


def test_access_control_passes_only_khepera_keys(tmp_path):
    pki = make_pki(tmp_path / "pki")
    robot_port, service_port = free_port(), free_port()
    robot_conf = config_from_doc("zenoh-tls-robot.json5", tmp_path / "robot.json5", pki, robot_port, service_port)
    service_conf = config_from_doc("zenoh-tls-service.json5", tmp_path / "service.json5", pki, robot_port, service_port)
    with contextlib.closing(zenoh.open(make_config(config_file=str(robot_conf)))) as robot, \
            contextlib.closing(_peer(service_conf, [f"tls/127.0.0.1:{robot_port}"])) as service:
        got: list[str] = []
        subs = [robot.declare_subscriber(k, lambda s: got.append(str(s.key_expr))) for k in ("khepera/**", "other/**")]
        deadline = time.monotonic() + 5
        while not robot.info.peers_zid() and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.3)
        for _ in range(10):
            service.put("khepera/test", "ok")
            service.put("other/secret", "no")
            time.sleep(0.02)
        time.sleep(0.3)
        for s in subs:
            s.undeclare()
        assert "khepera/test" in got and "other/secret" not in got, got
