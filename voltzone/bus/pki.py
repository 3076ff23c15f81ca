"""Identities of a deployment: a certificate authority, one certificate per process, signing keys.

``voltzone pki init DIR`` makes the CA (``ca.pem``, ``ca.key``); ``voltzone pki issue DIR NAME...``
gives each name an Ed25519 key (``NAME.key``) and a certificate the CA signed (``NAME.pem``) whose
common name is the identity.  The names say what a process may do on the bus:

* ``orchestrator`` sends steps and stops (sender -1);
* ``zoneN`` is zone N's agent (sender N);
* ``router...`` is a Zenoh router of a site (it forwards, it sends no record);
* ``observer...`` only reads (the operator console).

One key serves both layers: Zenoh's mutual TLS (rustls takes Ed25519 certificates) and the
signature of every record (:mod:`voltzone.bus.codec`), so a router that forwards a record cannot
forge it.  A host holds the CA certificate, every certificate (they are public) and its own key
only; the CA key stays where certificates are issued.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
import re
import time
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

from voltzone.errors import InputError

CA_CERT, CA_KEY = "ca.pem", "ca.key"
NAME = re.compile(r"^(orchestrator|zone\d{1,6}|router[A-Za-z0-9_-]{0,32}|observer[A-Za-z0-9_-]{0,32})$")
"""the identities a certificate may carry"""
DEFAULT_HOSTS = ("localhost", "127.0.0.1")


def sender_of(name: str) -> int | None:
    """The record sender id of an identity: -1 for the orchestrator, N for ``zoneN``, None otherwise."""
    if name == "orchestrator":
        return -1
    if name.startswith("zone") and name[4:].isdigit():
        return int(name[4:])
    return None


def _now() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


def _write_private(path: Path, data: bytes) -> None:
    """A key file readable by its owner only, written whole or not at all."""
    tmp = path.with_name(f".{path.name}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as fh:
        fh.write(data)
    os.replace(tmp, path)


def _write_public(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def _pem_key(key) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _pem_cert(cert) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return cert.public_bytes(serialization.Encoding.PEM)


def _name(cn: str):
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def init(folder: str | Path, days: int = 3650) -> Path:
    """Create the CA in ``folder`` (refused where one is there already); the CA certificate's path."""
    from cryptography import x509
    from cryptography.hazmat.primitives.asymmetric import ed25519

    d = Path(folder)
    if (d / CA_CERT).exists() or (d / CA_KEY).exists():
        raise InputError(str(d), "ca", CA_CERT, "the folder holds a CA already; voltzone does not replace it")
    d.mkdir(parents=True, exist_ok=True)
    key = ed25519.Ed25519PrivateKey.generate()
    now = _now()
    cert = (x509.CertificateBuilder().subject_name(_name("voltzone CA")).issuer_name(_name("voltzone CA"))
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                         content_commitment=False, key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, encipher_only=False, decipher_only=False),
                           critical=True)
            .sign(key, None))
    _write_private(d / CA_KEY, _pem_key(key))
    _write_public(d / CA_CERT, _pem_cert(cert))
    return d / CA_CERT


def _san(hosts: tuple[str, ...]):
    from cryptography import x509

    names = []
    for h in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            if not re.match(r"^[A-Za-z0-9.-]{1,253}$", h):
                raise InputError("--host", "host", h, "not a host name or IP address") from None
            names.append(x509.DNSName(h))
    return x509.SubjectAlternativeName(names)


def issue(folder: str | Path, names: list[str], hosts: tuple[str, ...] = DEFAULT_HOSTS,
          days: int = 365) -> list[Path]:
    """A key and a CA-signed certificate for each name (valid for TLS on ``hosts``); their paths."""
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric import ed25519
    from cryptography.x509.oid import ExtendedKeyUsageOID

    d = Path(folder)
    for n in names:
        if not NAME.match(n):
            raise InputError("pki issue", "name", n, "an identity is orchestrator, zoneN, router... or observer...")
    ca = _read_cert(d / CA_CERT)
    try:
        ca_key = serialization.load_pem_private_key((d / CA_KEY).read_bytes(), None)
    except (OSError, ValueError, TypeError) as exc:
        raise InputError(str(d / CA_KEY), "key", CA_KEY, f"cannot read the CA key: {exc}") from None
    san, now, out = _san(tuple(hosts)), _now(), []
    for n in names:
        key = ed25519.Ed25519PrivateKey.generate()
        cert = (x509.CertificateBuilder().subject_name(_name(n)).issuer_name(ca.subject)
                .public_key(key.public_key()).serial_number(x509.random_serial_number())
                .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days))
                .add_extension(san, critical=False)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                      ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
                .sign(ca_key, None))
        _write_private(d / f"{n}.key", _pem_key(key))
        _write_public(d / f"{n}.pem", _pem_cert(cert))
        out.append(d / f"{n}.pem")
    return out


def _read_cert(path: Path):
    from cryptography import x509

    try:
        return x509.load_pem_x509_certificate(path.read_bytes())
    except FileNotFoundError:
        raise InputError(str(path), "certificate", path.name, "missing (voltzone pki init / issue makes it)") from None
    except (OSError, ValueError) as exc:
        raise InputError(str(path), "certificate", path.name, f"not a PEM certificate: {exc}") from None


def _common_name(cert) -> str:
    from cryptography.x509.oid import NameOID

    attrs = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    return str(attrs[0].value) if attrs else ""


def _verified(path: Path, ca) -> object:
    """The certificate at ``path``, checked: issued by ``ca``, valid now, an Ed25519 key."""
    from cryptography.exceptions import InvalidSignature
    from cryptography.hazmat.primitives.asymmetric import ed25519

    cert = _read_cert(path)
    try:
        cert.verify_directly_issued_by(ca)
    except (ValueError, TypeError, InvalidSignature):
        raise InputError(str(path), "issuer", cert.issuer.rfc4514_string(), "not issued by the CA in ca.pem") from None
    now = _now()
    if not cert.not_valid_before_utc <= now <= cert.not_valid_after_utc:
        raise InputError(str(path), "validity", cert.not_valid_after_utc.isoformat(), "expired or not yet valid")
    if not isinstance(cert.public_key(), ed25519.Ed25519PublicKey):
        raise InputError(str(path), "key", type(cert.public_key()).__name__, "voltzone identities are Ed25519")
    return cert


def _raw_public(key) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)


class Signer:
    """Signs a record's bytes with an identity's private key (libsodium through PyNaCl: the X.509
    side is the cryptography package's, the per-record signatures are libsodium's, twice as fast
    to check)."""

    def __init__(self, name: str, key) -> None:
        from cryptography.hazmat.primitives import serialization
        from nacl.signing import SigningKey

        seed = key.private_bytes(serialization.Encoding.Raw, serialization.PrivateFormat.Raw,
                                 serialization.NoEncryption())
        self.name, self.sender, self._key = name, sender_of(name), SigningKey(seed)
        self.seconds = 0.0
        """CPU time spent signing so far (s, of the threads that signed)"""

    def sign(self, data: bytes) -> bytes:
        t = time.thread_time()
        signature = self._key.sign(data).signature
        self.seconds += time.thread_time() - t
        return signature


class Keyring:
    """Each sender's public key, from the certificates the CA issued: verifies a record's signature."""

    def __init__(self, keys: dict[int, object]) -> None:
        """``keys``: sender -> Ed25519 public key (the cryptography package's)."""
        from nacl.signing import VerifyKey

        self.keys = {s: VerifyKey(_raw_public(k)) for s, k in keys.items()}
        self.seconds = 0.0
        """CPU time spent checking signatures so far (s)"""

    def verify(self, sender: int, data: bytes, signature: bytes) -> bool:
        from nacl.exceptions import BadSignatureError

        key = self.keys.get(sender)
        if key is None:
            return False
        t = time.thread_time()
        try:
            key.verify(data, signature)
        except (BadSignatureError, ValueError, TypeError):
            return False
        finally:
            self.seconds += time.thread_time() - t
        return True


def crypto_seconds(signer: Signer | None, keyring: Keyring | None) -> float:
    """CPU time a process's signer and keyring spent so far (s; 0 without identities)."""
    return (signer.seconds if signer else 0.0) + (keyring.seconds if keyring else 0.0)


@dataclass(frozen=True)
class Credentials:
    """One process's identity in a PKI folder: its key and certificate, the CA's and every peer's."""

    folder: Path
    identity: str

    @classmethod
    def load(cls, folder: str | Path, identity: str) -> Credentials:
        """Checked now, before any work: the CA, this identity's certificate (issued by the CA, valid,
        its common name the identity) and its key (the certificate's)."""
        d = Path(folder)
        if not d.is_dir():
            raise InputError("--pki", "pki", str(d), "not a folder (voltzone pki init makes one)")
        if not NAME.match(identity):
            raise InputError("--identity", "identity", identity, "an identity is orchestrator, zoneN, router... "
                             "or observer...")
        creds = cls(d, identity)
        cert = _verified(creds.cert, creds.ca)
        if _common_name(cert) != identity:
            raise InputError(str(creds.cert), "common name", _common_name(cert), f"expected {identity}")
        if creds._key.public_key() != cert.public_key():
            raise InputError(str(creds.key), "key", creds.key.name, f"does not match {creds.cert.name}")
        return creds

    @property
    def cert(self) -> Path:
        return self.folder / f"{self.identity}.pem"

    @property
    def key(self) -> Path:
        return self.folder / f"{self.identity}.key"

    @cached_property
    def ca(self):
        return _read_cert(self.folder / CA_CERT)

    @cached_property
    def _key(self):
        from cryptography.hazmat.primitives import serialization
        from cryptography.hazmat.primitives.asymmetric import ed25519

        try:
            key = serialization.load_pem_private_key(self.key.read_bytes(), None)
        except FileNotFoundError:
            raise InputError(str(self.key), "key", self.key.name, "missing (voltzone pki issue makes it)") from None
        except (OSError, ValueError, TypeError) as exc:
            raise InputError(str(self.key), "key", self.key.name, f"cannot read: {exc}") from None
        if not isinstance(key, ed25519.Ed25519PrivateKey):
            raise InputError(str(self.key), "key", type(key).__name__, "voltzone identities are Ed25519")
        return key

    def signer(self) -> Signer:
        return Signer(self.identity, self._key)

    def keyring(self) -> Keyring:
        """The public key of every sender (orchestrator, zones) whose certificate is in the folder."""
        keys = {}
        for path in sorted(self.folder.glob("*.pem")):
            if path.name == CA_CERT:
                continue
            cert = _verified(path, self.ca)
            sender = sender_of(_common_name(cert))
            if sender is not None:
                keys[sender] = cert.public_key()
        return Keyring(keys)

    def names(self) -> list[str]:
        """The identities whose certificates are in the folder (unchecked)."""
        return sorted(p.stem for p in self.folder.glob("*.pem") if p.name != CA_CERT and NAME.match(p.stem))

    def tls(self) -> dict:
        """Zenoh's ``transport/link/tls`` section: mutual TLS with this identity, peers checked by the CA."""
        ca, cert, key = str(self.folder / CA_CERT), str(self.cert), str(self.key)
        return {"root_ca_certificate": ca, "enable_mtls": True, "verify_name_on_connect": True,
                "listen_certificate": cert, "listen_private_key": key,
                "connect_certificate": cert, "connect_private_key": key}


__all__ = ["Credentials", "Keyring", "Signer", "crypto_seconds", "init", "issue", "sender_of"]
