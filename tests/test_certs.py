"""Certificates, the router's network configuration and the teleop gate, without a process
(the stack over TLS is tests/test_security.py)."""

import json
import math
import stat

import pytest
from cryptography import x509
from cryptography.hazmat.primitives.serialization import Encoding
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from services.router import router_config
from whleaper.errors import InvalidInputError
from whleaper.modes.teleop import TeleopGate
from whleaper.net.security import Bundle, make_certificates, router_access_control
from whleaper.net.transport import NETWORK_CONFIG, is_loopback, make_config
from whleaper.wire.messages import TELEOP_CLOCK_BOUND_S, Teleop
from whleaper.wire.rights import RIGHTS


def _cert(bundle: Bundle) -> x509.Certificate:
    return x509.load_pem_x509_certificate(bundle.certificate.read_bytes())


def test_whleaper_certs_makes_an_authority_and_role_certificates_it_signed(tmp_path):
    bundles = make_certificates(tmp_path, hosts=["robot.local", "192.168.1.20"], operators=["alice"], observers=["bob"])
    by_name = {b.directory.name: b for b in bundles}
    assert set(by_name) == {"robot", "operator-alice", "observer-bob"}
    ca = x509.load_pem_x509_certificate((tmp_path / "ca/ca.pem").read_bytes())
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    for name, bundle in by_name.items():
        cert = _cert(bundle)
        assert cert.version == x509.Version.v3
        cert.verify_directly_issued_by(ca)  # raises if another key signed it
        assert bundle.ca.read_bytes() == (tmp_path / "ca/ca.pem").read_bytes()
        assert stat.S_IMODE(bundle.key.stat().st_mode) == 0o600  # a private key only its owner reads
        eku = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        role = name.split("-")[0]
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == role
        assert list(eku) == [ExtendedKeyUsageOID.SERVER_AUTH if role == "robot" else ExtendedKeyUsageOID.CLIENT_AUTH]
    sans = _cert(by_name["robot"]).extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert {"localhost", "robot.local"} <= set(sans.get_values_for_type(x509.DNSName))
    assert {str(a) for a in sans.get_values_for_type(x509.IPAddress)} == {"127.0.0.1", "192.168.1.20"}
    # Run again: the authority is kept (the bundles made before stay valid), a new operator is signed by it.
    (carol,) = make_certificates(tmp_path, operators=["carol"])
    _cert(carol).verify_directly_issued_by(ca)
    assert (tmp_path / "ca/ca.pem").read_bytes() == ca.public_bytes(Encoding.PEM)
    with pytest.raises(InvalidInputError, match="name"):
        make_certificates(tmp_path, operators=["../evil"])


def test_the_router_refuses_plain_tcp_off_loopback_and_tls_without_certificates(tmp_path):
    assert is_loopback("tcp/127.0.0.1:7447") and is_loopback("tcp/[::1]:7447") and is_loopback("tcp/localhost:1")
    assert not is_loopback("tcp/0.0.0.0:7447") and not is_loopback("tcp/192.168.1.20:7447")
    assert is_loopback("127.0.0.1") and is_loopback("localhost") and not is_loopback("0.0.0.0") and not is_loopback("::")
    with pytest.raises(InvalidInputError, match="tls"):
        router_config(["tcp/0.0.0.0:7447"])
    with pytest.raises(InvalidInputError, match="--certs"):
        router_config(["tls/0.0.0.0:7448"])
    with pytest.raises(InvalidInputError, match="ca.pem is missing"):
        router_config(["tls/0.0.0.0:7448"], tmp_path / "nothing", "r1")
    make_certificates(tmp_path)
    config = router_config(["tcp/127.0.0.1:7447", "tls/0.0.0.0:7448"], tmp_path / "robot", "r1")
    assert json.loads(config.get_json("transport/link/tls/enable_mtls")) is True
    acl = json.loads(config.get_json("access_control"))
    assert acl["enabled"] and acl["default_permission"] == "deny"


def test_the_rights_give_each_role_only_its_table_and_the_network_config_is_tls_only():
    acl = router_access_control("r1")
    rules = {r["id"]: r for r in acl["rules"]}
    subjects = {s["id"]: s for s in acl["subjects"]}
    assert subjects["robot"]["link_protocols"] == ["tcp"] and subjects["robot"]["interfaces"] in (["lo"], ["lo0"])
    for role in RIGHTS:
        assert subjects[role] == {"id": role, "cert_common_names": [role], "link_protocols": ["tls"]}
        (policy,) = [p for p in acl["policies"] if p["subjects"] == [role]]
        granted = {(m, f, k) for rid in policy["rules"] for m in rules[rid]["messages"] for f in rules[rid]["flows"]
                   for k in rules[rid]["key_exprs"]}
        puts_in = {k for m, f, k in granted if m == "put" and f == "ingress"}
        assert puts_in == {f"whleaper/r1/{k}" for r in RIGHTS[role] if r.action == "put" for k in r.keys}
        assert "whleaper/r1/command" not in puts_in and "whleaper/r1/state" not in puts_in
        assert not any(k.endswith(("/state", "/command")) for _, _, k in granted)  # nor watch them
        queries = {k for m, f, k in granted if m == "query"}
        assert queries == ({"whleaper/r1/rpc/mode", "whleaper/r1/rpc/kinematics/*", "whleaper/r1/rpc/sim",
                            "whleaper/r1/rpc/bridge"} if role == "operator" else set())
        assert "whleaper/r1/estop" in puts_in  # every role may stop the robot
    config = make_config(NETWORK_CONFIG)
    assert json.loads(config.get_json("mode")) == "client"
    assert json.loads(config.get_json("listen/endpoints")) == []
    assert all(ep.startswith("tls/") for ep in json.loads(config.get_json("connect/endpoints")))
    assert json.loads(config.get_json("transport/link/tls/enable_mtls")) is True


def test_the_teleop_gate_drops_replays_and_stale_messages_and_always_passes_an_estop():
    gate, now = TeleopGate(), 1.7e9
    assert gate.bound_s == TELEOP_CLOCK_BOUND_S == 0.5
    assert gate.admit(Teleop(client_id=1, seq=5, t_s=now), now)
    assert not gate.admit(Teleop(client_id=1, seq=5, t_s=now + 0.01), now + 0.01)  # the same seq again
    assert not gate.admit(Teleop(client_id=1, seq=4, t_s=now + 0.02), now + 0.02)  # an older one
    assert gate.admit(Teleop(client_id=1, seq=6, t_s=now + 0.03), now + 0.03)
    assert gate.admit(Teleop(client_id=2, seq=1, t_s=now + 0.03), now + 0.03)  # per client
    assert not gate.admit(Teleop(client_id=3, seq=1, t_s=now - 0.6), now)  # stale: 0.6 s behind
    assert not gate.admit(Teleop(client_id=3, seq=2, t_s=now + 0.6), now)  # 0.6 s ahead
    assert not gate.admit(Teleop(client_id=3, seq=3, t_s=math.nan), now)
    assert gate.admit(Teleop(client_id=3, seq=4, t_s=now + 0.4), now)  # within the bound
    assert gate.counters() == {"replayed": 2, "stale": 3}
    assert gate.stale_report_due() and not gate.stale_report_due()  # told once for these three
    assert gate.last_offset_s is not None and math.isnan(gate.last_offset_s)
    # An emergency stop passes, replayed or stale, and is not counted as dropped.
    assert gate.admit(Teleop(client_id=1, seq=1, t_s=now, estop=True), now + 0.05)
    assert gate.admit(Teleop(client_id=9, seq=1, t_s=now - 100.0, estop=True), now)
    assert gate.counters() == {"replayed": 2, "stale": 3}
    # A restarted client counting from 1 again: admitted once its stamp is past the bound after its last.
    assert not gate.admit(Teleop(client_id=1, seq=1, t_s=now + 0.3), now + 0.3)
    assert gate.admit(Teleop(client_id=1, seq=1, t_s=now + 0.6), now + 0.6)
    # A flood of client ids does not grow the table past its size.
    small = TeleopGate(max_clients=4)
    for cid in range(1, 100):
        assert small.admit(Teleop(client_id=cid, seq=1, t_s=now), now)
    assert len(small._last) == 4
