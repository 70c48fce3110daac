"""Who may talk to the robot over a network: certificates, TLS with client authentication, and
the rights of each role per key (docs/security.md).

- The robot's own processes talk over loopback TCP, without certificates, and may do everything
  under ``whleaper/<robot id>/``.
- Every other machine connects to the robot's router over ``tls/…`` with mutual authentication: a
  certificate signed by the robot's certificate authority, whose common name is its role
  (``operator`` or ``observer``). The router applies :data:`RIGHTS` with zenoh's
  ``access_control``, default deny.

The robot's peers listen on loopback only, so the router is the one way in from the network: the
rights are applied there, once, and the 1 kHz path between the robot's peers carries no check.

:func:`make_certificates` writes the authority and the certificates (``whleaper certs``);
:func:`router_access_control` builds the router's rule set from :data:`RIGHTS`, and docs/protocol.md's
rights table is generated from the same table (whleaper/wire/rights.py).
"""

from __future__ import annotations

import datetime
import ipaddress
import os
import socket
from dataclasses import dataclass
from pathlib import Path

from whleaper.errors import InvalidInputError
from whleaper.wire.rights import RIGHTS, ROLES

#: The common name of the robot's own certificate (the router's TLS server certificate).
ROBOT_NAME = "robot"


#: zenoh message types and flows of each action (egress: from the router to the remote; ingress:
#: from the remote into the router). A put needs the router's subscriber declaration to reach the
#: remote (else the remote's session never sends it); a subscription needs the puts to leave the
#: router; a query needs the queryable's declaration and the replies.
_ACTION_RULES = {
    "put": ((("put",), ("ingress",)), (("declare_subscriber",), ("ingress", "egress"))),
    "subscribe": ((("declare_subscriber",), ("ingress",)), (("put",), ("egress",))),
    "query": ((("query",), ("ingress",)), (("reply", "declare_queryable"), ("egress",))),
    "liveliness": ((("liveliness_query", "declare_liveliness_subscriber"), ("ingress",)),
                   (("liveliness_token", "reply"), ("egress",))),
}


def router_access_control(robot_id: str) -> dict:
    """zenoh's ``access_control`` section of the robot's router, default deny: the robot's own
    processes (plain TCP on the loopback interface) may do everything under ``whleaper/<robot id>/``,
    each remote role what :data:`RIGHTS` says, on TLS links whose certificate has that common name."""
    prefix = f"whleaper/{robot_id}"
    every = ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable", "liveliness_token",
             "liveliness_query", "declare_liveliness_subscriber"]
    rules = [{"id": "robot", "messages": every, "flows": ["ingress", "egress"], "permission": "allow",
              "key_exprs": [f"{prefix}/**"]}]
    subjects = [{"id": "robot", "interfaces": [_loopback_interface()], "link_protocols": ["tcp"]}]
    policies = [{"id": "robot", "rules": ["robot"], "subjects": ["robot"]}]
    for role, rights in RIGHTS.items():
        ids = []
        for right in rights:
            for n, (messages, flows) in enumerate(_ACTION_RULES[right.action]):
                rule_id = f"{role}-{right.action}-{n}"
                rules.append({"id": rule_id, "messages": list(messages), "flows": list(flows), "permission": "allow",
                              "key_exprs": [f"{prefix}/{key}" for key in right.keys]})
                ids.append(rule_id)
        subjects.append({"id": role, "cert_common_names": [role], "link_protocols": ["tls"]})
        policies.append({"id": role, "rules": ids, "subjects": [role]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def _loopback_interface() -> str:
    """The loopback interface's name (``lo`` on Linux, ``lo0`` on macOS)."""
    try:
        names = {name for _, name in socket.if_nameindex()}
    except OSError:
        names = set()
    return "lo0" if "lo0" in names and "lo" not in names else "lo"


# --- certificates ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Bundle:
    """The three files one party needs: the authority's certificate, its own certificate and key."""

    directory: Path

    @property
    def ca(self) -> Path:
        return self.directory / "ca.pem"

    @property
    def certificate(self) -> Path:
        return self.directory / "cert.pem"

    @property
    def key(self) -> Path:
        return self.directory / "key.pem"

    def check(self) -> Bundle:
        """This bundle, or a typed error naming the missing file."""
        for path in (self.ca, self.certificate, self.key):
            if not path.is_file():
                raise InvalidInputError(f"certificates {self.directory}: {path.name} is missing "
                                        "(make them with `whleaper certs`, docs/security.md)")
        return self

    def common_name(self) -> str:
        from cryptography import x509
        from cryptography.x509.oid import NameOID
        cert = x509.load_pem_x509_certificate(self.certificate.read_bytes())
        return cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value


def _write_private(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def _new_key():
    from cryptography.hazmat.primitives.asymmetric import ec
    return ec.generate_private_key(ec.SECP256R1())


def _pem_key(key) -> bytes:
    from cryptography.hazmat.primitives import serialization
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _pem(cert) -> bytes:
    from cryptography.hazmat.primitives import serialization
    return cert.public_bytes(serialization.Encoding.PEM)


def _name(common_name: str, unit: str | None = None):
    from cryptography import x509
    from cryptography.x509.oid import NameOID
    parts = [x509.NameAttribute(NameOID.ORGANIZATION_NAME, "Whleaper"), x509.NameAttribute(NameOID.COMMON_NAME, common_name)]
    if unit:
        parts.insert(1, x509.NameAttribute(NameOID.ORGANIZATIONAL_UNIT_NAME, unit))
    return x509.Name(parts)


def _sign(builder, ca_key):
    from cryptography.hazmat.primitives import hashes
    return builder.sign(ca_key, hashes.SHA256())


class Authority:
    """A certificate authority in a directory (``ca/ca.pem``, ``ca/ca.key``): made once, then used
    to sign each party's bundle (``robot/``, ``operator-<name>/``, ``observer-<name>/``)."""

    def __init__(self, directory: Path, days: int = 3650):
        from cryptography import x509
        from cryptography.hazmat.primitives import serialization
        self.directory = Path(directory)
        self.days = days
        cert_path, key_path = self.directory / "ca" / "ca.pem", self.directory / "ca" / "ca.key"
        if cert_path.is_file() and key_path.is_file():
            self.key = serialization.load_pem_private_key(key_path.read_bytes(), password=None)
            self.cert = x509.load_pem_x509_certificate(cert_path.read_bytes())
            self.made = False
            return
        self.key = _new_key()
        name = _name("Whleaper robot CA")
        now = datetime.datetime.now(datetime.UTC)
        builder = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(self.key.public_key())
                   .serial_number(x509.random_serial_number()).not_valid_before(now - datetime.timedelta(minutes=5))
                   .not_valid_after(now + datetime.timedelta(days=days))
                   .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
                   .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                                content_commitment=False, key_encipherment=False, data_encipherment=False,
                                                key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
                   .add_extension(x509.SubjectKeyIdentifier.from_public_key(self.key.public_key()), critical=False))
        self.cert = _sign(builder, self.key)
        _write_private(key_path, _pem_key(self.key))
        cert_path.write_bytes(_pem(self.cert))
        self.made = True

    def issue(self, role: str, name: str | None = None, hosts: list[str] = ()) -> Bundle:
        """Signs a bundle: ``role`` ``"robot"`` is the router's server certificate (for ``hosts``:
        names and addresses the operators connect to), ``"operator"`` and ``"observer"`` client
        certificates whose common name is the role (``name``, the holder, is in the unit)."""
        from cryptography import x509
        from cryptography.x509.oid import ExtendedKeyUsageOID
        if role != ROBOT_NAME and role not in ROLES:
            raise InvalidInputError(f"role {role!r}: expected robot, {' or '.join(ROLES)}")
        directory = self.directory / (role if role == ROBOT_NAME else f"{role}-{_check_name(name)}")
        key = _new_key()
        now = datetime.datetime.now(datetime.UTC)
        builder = (x509.CertificateBuilder().subject_name(_name(role, name)).issuer_name(self.cert.subject)
                   .public_key(key.public_key()).serial_number(x509.random_serial_number())
                   .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=self.days))
                   .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                   .add_extension(x509.KeyUsage(digital_signature=True, key_encipherment=False, content_commitment=False,
                                                data_encipherment=False, key_agreement=True, key_cert_sign=False,
                                                crl_sign=False, encipher_only=False, decipher_only=False), critical=True)
                   .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(self.key.public_key()), critical=False))
        if role == ROBOT_NAME:  # a server certificate only: it cannot be used to connect as a client
            sans = [_san(h) for h in ["localhost", "127.0.0.1", *hosts]]
            builder = (builder.add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
                       .add_extension(x509.SubjectAlternativeName(list(dict.fromkeys(sans))), critical=False))
        else:  # a client certificate only (zenoh's mTLS needs X.509 v3 with clientAuth)
            builder = builder.add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
        cert = _sign(builder, self.key)
        bundle = Bundle(directory)
        _write_private(bundle.key, _pem_key(key))
        bundle.certificate.write_bytes(_pem(cert))
        bundle.ca.write_bytes(_pem(self.cert))
        return bundle


def _check_name(name: str | None) -> str:
    if not name or not all(c.isalnum() or c in "-_." for c in name) or len(name) > 64:
        raise InvalidInputError(f"name {name!r}: use 1 to 64 letters, digits, '-', '_' or '.'")
    return name


def _san(host: str):
    from cryptography import x509
    try:
        return x509.IPAddress(ipaddress.ip_address(host))
    except ValueError:
        return x509.DNSName(host)


def make_certificates(directory: Path, hosts: list[str] = (), operators: list[str] = (), observers: list[str] = (),
                      days: int = 3650) -> list[Bundle]:
    """The authority (made once, reused after), the robot's bundle (made when missing or when
    ``hosts`` are given) and one bundle per operator and observer name; returns the bundles written."""
    ca = Authority(directory, days)
    out = []
    if ca.made or hosts or not Bundle(Path(directory) / ROBOT_NAME).certificate.is_file():
        out.append(ca.issue(ROBOT_NAME, hosts=list(hosts)))
    out += [ca.issue("operator", name) for name in operators]
    out += [ca.issue("observer", name) for name in observers]
    return out


def tls_settings(bundle: Bundle, listen: bool) -> dict:
    """zenoh's ``transport/link/tls`` section for one party: a client (``listen=False``) presents
    its certificate and checks the robot's; the router (``listen=True``) presents the robot's and
    requires a client certificate signed by the same authority (mutual TLS)."""
    bundle.check()
    side = "listen" if listen else "connect"
    return {"root_ca_certificate": str(bundle.ca), f"{side}_private_key": str(bundle.key),
            f"{side}_certificate": str(bundle.certificate), "enable_mtls": True, "verify_name_on_connect": True}
