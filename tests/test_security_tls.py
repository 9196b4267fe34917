"""Zenoh's own transport security, with certificates made here (a CA and per-member certificates, cryptography
package), on 127.0.0.1 only: swarm-sitl flies a short mission with the hub and every agent on mutual TLS from a
JSON5 config file; a deny-by-default access-control list lets a vehicle put only on its own keys (a vehicle's
certificate cannot put on another vehicle's key at all), and a plain-TCP session gets nothing through."""

from __future__ import annotations

import datetime
import ipaddress
import json
import re
import subprocess
import sys
import time
from pathlib import Path

import zenoh
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from swarm_bridge.auth import BusAuth
from swarm_bridge.bus import Bus, status_key, zenoh_config
from swarm_bridge.keys import GROUND_ID, make_key_dir
from swarm_bridge.payload import Mission
from swarm_bridge.sitl.ground_station import GroundStation
from swarm_bridge.ports import free_tcp_port

ROOT = Path(__file__).resolve().parents[1]
POLICY = ROOT / "tests" / "data" / "policy_smoke"


class Pki:
    """A throw-away CA issuing certificates for 127.0.0.1, one per member name (the name is the certificate's CN)."""

    def __init__(self, folder: Path):
        self.folder = folder
        folder.mkdir(parents=True, exist_ok=True)
        self.now = datetime.datetime.now(datetime.timezone.utc)
        self.key = ec.generate_private_key(ec.SECP256R1())
        self.name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "swarm test CA")])
        ca = (self._builder(self.name, self.key.public_key())
              .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
              .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                                           data_encipherment=False, key_agreement=False, key_cert_sign=True,
                                           crl_sign=True, encipher_only=False, decipher_only=False), critical=True)
              .sign(self.key, hashes.SHA256()))
        self.ca = folder / "ca.pem"
        self.ca.write_bytes(ca.public_bytes(serialization.Encoding.PEM))

    def _builder(self, subject, public_key):
        return (x509.CertificateBuilder().subject_name(subject).issuer_name(self.name).public_key(public_key)
                .serial_number(x509.random_serial_number()).not_valid_before(self.now - datetime.timedelta(minutes=5))
                .not_valid_after(self.now + datetime.timedelta(hours=2)))

    def issue(self, cn: str) -> tuple[Path, Path]:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (self._builder(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)]), key.public_key())
                .add_extension(x509.SubjectAlternativeName([x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]), critical=False)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                               critical=False)
                .sign(self.key, hashes.SHA256()))
        crt, pem = self.folder / f"{cn}.crt", self.folder / f"{cn}.key"
        crt.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        pem.write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                          serialization.NoEncryption()))
        return crt, pem

    def config(self, cn: str, path: Path, access_control: dict | None = None, **endpoints) -> Path:
        """A Zenoh JSON5 config: peer mode, no multicast, mutual TLS with this member's certificate."""
        crt, pem = self.issue(cn)
        doc = {"mode": "peer", "scouting": {"multicast": {"enabled": False}},
               "transport": {"link": {"tls": {"root_ca_certificate": str(self.ca), "enable_mtls": True,
                                              "listen_certificate": str(crt), "listen_private_key": str(pem),
                                              "connect_certificate": str(crt), "connect_private_key": str(pem)}}},
               **{k: {"endpoints": v} for k, v in endpoints.items()}}
        if access_control is not None:
            doc["access_control"] = access_control
        path.write_text("// written by the test: mutual TLS on 127.0.0.1\n" + json.dumps(doc, indent=2))
        return path


def wait_for(cond, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.02)


def test_swarm_sitl_flies_a_mission_over_mutual_tls(tmp_path):
    pki = Pki(tmp_path / "pki")
    cfg = pki.config("swarm", tmp_path / "zenoh-tls.json5")
    out = tmp_path / "sitl"
    r = subprocess.run([sys.executable, "-m", "swarm_bridge.sitl.launcher", "--world", "world1", "--policy", str(POLICY),
                        "--episodes", "1", "--speed", "10", "--episode-steps", "40", "--altitude-base", "5",
                        "--altitude-step", "1", "--no-plots", "--zenoh-config", str(cfg), "--out", str(out)],
                       capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stdout + r.stderr
    assert re.search(r"Zenoh hub tls/127\.0\.0\.1:\d+", r.stdout), r.stdout
    doc = json.loads((out / "summary.json").read_text())
    assert doc["episodes"] == 1 and not doc["errors"], doc["errors"]
    rec = doc["records"][0]
    assert rec["length"] >= 1 and rec["agents_held"], rec  # the mission ran and ended over TLS
    logs = list((out / "episodes").glob("*/agent*.log"))
    assert len(logs) == 2 and all("-> flying" in p.read_text() for p in logs)


def test_acl_lets_a_vehicle_put_only_on_its_own_keys_and_plain_tcp_gets_nothing(tmp_path):
    pki = Pki(tmp_path / "pki")
    keys = tmp_path / "keys"
    make_key_dir(keys, "acl", 2)
    port = free_tcp_port()
    acl = {"enabled": True, "default_permission": "deny",
           "rules": [{"id": "own-keys", "permission": "allow", "flows": ["ingress"], "messages": ["put"],
                      "key_exprs": ["swarm/acl/uav/1/**"]},
                     {"id": "subscribe", "permission": "allow", "flows": ["ingress", "egress"],
                      "messages": ["declare_subscriber"], "key_exprs": ["swarm/acl/**"]},
                     {"id": "hear", "permission": "allow", "flows": ["egress"], "messages": ["put"],
                      "key_exprs": ["swarm/acl/**"]}],
           "subjects": [{"id": "uav1", "cert_common_names": ["uav1"]}],
           "policies": [{"rules": ["own-keys", "subscribe", "hear"], "subjects": ["uav1"]}]}
    hub_cfg = pki.config("ground", tmp_path / "hub.json5", access_control=acl, listen=[f"tls/127.0.0.1:{port}"])
    uav_cfg = pki.config("uav1", tmp_path / "uav1.json5", connect=[f"tls/127.0.0.1:{port}"])
    gs = GroundStation("acl", auth=BusAuth.from_key_dir(keys, GROUND_ID), config_file=hub_cfg)
    missions: list[Mission] = []
    uav = Bus("acl", 1, 9, vehicle_clock=lambda: None, on_mission=missions.append, auth=BusAuth.from_key_dir(keys, 1),
              config_file=uav_cfg).open()
    rogue = zenoh.open(zenoh_config(config_file=uav_cfg))  # a second session holding vehicle 1's certificate
    plain = zenoh.open(zenoh_config(connect=[f"tcp/127.0.0.1:{port}"]))
    heard: list[str] = []
    spy = gs.session.declare_subscriber("swarm/acl/**", lambda s: heard.append(str(s.key_expr)))
    try:
        wait_for(lambda: (uav.publish_status({"id": 1, "state": "ready"}) or 1 in gs.status), 15, "uav 1's status")
        wait_for(lambda: (gs.publish(Mission(1, "active", (1.0, 2.0))) or missions), 15, "the mission to uav 1")
        signed_by_2 = BusAuth.from_key_dir(keys, 2).signer
        probe = "swarm/acl/uav/1/probe"  # the rogue session's own key: the positive control
        for _ in range(20):
            data = signed_by_2.seal(status_key("acl", 2), b'{"v":1,"id":2,"state":"ready"}')
            rogue.put(status_key("acl", 2), data)  # vehicle 1's certificate, vehicle 2's key expression
            rogue.put(probe, b"probe")  # allowed: what it sends on its own keys is routed
            plain.put(status_key("acl", 2), data)  # no certificate at all
            time.sleep(0.02)
        # the rogue session's traffic reached the hub (so a refusal below is the ACL's, not a session never routed)
        wait_for(lambda: probe in heard, 15, "the rogue session's put on its own key")
        time.sleep(0.5)
        assert 2 not in gs.status and status_key("acl", 2) not in heard, heard
        assert gs.counters()["dropped"] == {}  # refused by the access-control list, never delivered at all
    finally:
        spy.undeclare()
        plain.close()
        rogue.close()
        uav.close()
        gs.close()
