"""Certificates of a secure deployment: a CA of its own and one certificate per process.

A process identity is ``(role, id)``, the pair of its presence token; its certificate's
common name is ``<role>/<id>`` (``observer/south``), which the router's access control
(swarm.app.access) matches. ``ensure_certificates(DIR, identities)`` creates a CA in
``DIR`` (``ca.pem``, ``ca.key``) unless one is there, and a certificate per identity
(``<role>.<id>.pem`` and ``.key``) unless a valid one is there, for ``localhost``,
``127.0.0.1`` and the ``hosts`` given. Keys are ECDSA P-256, private key files mode 0600,
made by the ``cryptography`` package or, without it, the ``openssl`` program. The CA key
stays in ``DIR`` so that more certificates can be issued later: keep that directory
private. docs/security.md has the whole design.
"""

from __future__ import annotations

import datetime
import ipaddress
import logging
import os
import shutil
import subprocess
import tempfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from swarm.wire import keys

log = logging.getLogger(__name__)

CA_NAME = "ca"
DEFAULT_DAYS = 365
DEFAULT_HOSTS = ("localhost", "127.0.0.1")
RENEW_DAYS = 7  # an existing certificate valid for less than this is issued again

# Roles that may not be identities: their own subtree would hold other processes' keys.
RESERVED_ROLES = frozenset({"presence"})


class CertError(ValueError):
    """Certificates that cannot be made or used; the message says which and why."""


# --------------------------------------------------------------------------------------
# Identities


@dataclass(frozen=True, order=True)
class Identity:
    """A process as the router's access control sees it: the role and id of its presence."""

    role: str
    id: str

    def __post_init__(self) -> None:
        keys.validate_id(self.role, "role")
        keys.validate_id(self.id, "id")
        if self.role in RESERVED_ROLES:
            raise keys.KeyExprError(f"role {self.role!r} is reserved")

    @property
    def common_name(self) -> str:
        """``<role>/<id>``: the certificate's common name, matched by the router."""
        return f"{self.role}/{self.id}"

    @property
    def stem(self) -> str:
        """``<role>.<id>``: the name of its certificate and key files."""
        return f"{self.role}.{self.id}"

    def __str__(self) -> str:
        return self.common_name


MONITOR = Identity("monitor", "launcher")
"""The launcher's own client (the monitor): read-only."""


def parse_identity(text: str) -> Identity:
    """``observer/south`` -> Identity("observer", "south"); KeyExprError if malformed."""
    role, sep, process_id = text.partition("/")
    if not sep:
        raise keys.KeyExprError(f"expected ROLE/ID (e.g. 'observer/o1'), got {text!r}")
    return Identity(role, process_id)


def unique_identities(identities: Iterable[Identity]) -> tuple[Identity, ...]:
    """Identities in order without repeats; CertError if two would share file names."""
    out: dict[Identity, None] = dict.fromkeys(identities)
    stems: dict[str, Identity] = {}
    for identity in out:
        other = stems.setdefault(identity.stem, identity)
        if other != identity:
            raise CertError(
                f"{other} and {identity} would share the file names {identity.stem}.pem/.key"
            )
        if identity.stem == CA_NAME:
            raise CertError(f"{identity}: {CA_NAME}.pem is the CA's file")
    return tuple(out)


@dataclass(frozen=True)
class TlsPaths:
    """A process's files in a certificate directory."""

    ca: Path
    cert: Path
    key: Path

    def args(self) -> tuple[str, ...]:
        """The zenoh flags of swarm.wire.config: ``--tls-ca A --tls-cert B --tls-key C``."""
        return ("--tls-ca", str(self.ca), "--tls-cert", str(self.cert), "--tls-key", str(self.key))


def paths(directory: str | Path, identity: Identity) -> TlsPaths:
    """Where ``identity``'s certificate and key are (or go) in ``directory``."""
    d = Path(directory)
    return TlsPaths(d / f"{CA_NAME}.pem", d / f"{identity.stem}.pem", d / f"{identity.stem}.key")


# --------------------------------------------------------------------------------------
# Making certificates


@dataclass
class Report:
    """What ``ensure_certificates`` did: identities whose certificate it made or kept."""

    directory: Path
    ca_created: bool = False
    created: list[Identity] = field(default_factory=list)
    kept: list[Identity] = field(default_factory=list)
    backend: str = ""


def ensure_certificates(
    directory: str | Path,
    identities: Iterable[Identity],
    *,
    hosts: Sequence[str] = (),
    days: int = DEFAULT_DAYS,
    renew: bool = False,
    backend: str | None = None,
) -> Report:
    """A CA in ``directory`` and a valid certificate for each identity; what was done.

    An existing CA is kept (its certificates stay valid); an existing certificate is kept
    when it is signed by that CA, has the identity's name and every host, and is valid for
    at least RENEW_DAYS more days; otherwise (or with ``renew``) it is issued again. A new
    CA means every certificate is issued again. ``backend`` forces "cryptography" or
    "openssl" (default: the package when importable).
    """
    if days < 1:
        raise CertError(f"days must be at least 1, got {days}")
    chosen = _backend(backend)
    wanted = unique_identities(identities)
    sans = tuple(dict.fromkeys((*DEFAULT_HOSTS, *hosts)))
    for host in sans:
        check_host(host)
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    report = Report(d, backend=chosen.name)
    ca_cert, ca_key = d / f"{CA_NAME}.pem", d / f"{CA_NAME}.key"
    if not (ca_cert.is_file() and ca_key.is_file()):
        chosen.make_ca(ca_cert, ca_key, f"flowswarm CA ({d.resolve().name})", days)
        report.ca_created = True
        log.info("made a new CA in %s", d)
    for identity in wanted:
        p = paths(d, identity)
        fresh = not report.ca_created and not renew
        if fresh and p.cert.is_file() and p.key.is_file():
            if chosen.valid(p.cert, p.key, ca_cert, identity.common_name, sans, RENEW_DAYS):
                report.kept.append(identity)
                continue
        chosen.issue(p.cert, p.key, ca_cert, ca_key, identity.common_name, sans, days)
        report.created.append(identity)
    return report


def check_host(host: str) -> None:
    """CertError unless ``host`` is a DNS name or an IP address (a certificate's SAN)."""
    try:
        ipaddress.ip_address(host)
        return
    except ValueError:
        pass
    labels = host.split(".")
    if not host or len(host) > 253 or not all(_dns_label(label) for label in labels):
        raise CertError(f"not a host name or IP address: {host!r}")


def _dns_label(label: str) -> bool:
    return (
        0 < len(label) <= 63
        and label[0] != "-"
        and label[-1] != "-"
        and all(c.isascii() and (c.isalnum() or c == "-") for c in label)
    )


def _write_private(path: Path, data: bytes) -> None:
    """Write a private key readable by its owner only (created 0600, replaced atomically)."""
    tmp = path.with_name(f".{path.name}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


class _Backend:
    name = ""

    def make_ca(self, cert: Path, key: Path, common_name: str, days: int) -> None:
        raise NotImplementedError

    def issue(
        self,
        cert: Path,
        key: Path,
        ca_cert: Path,
        ca_key: Path,
        common_name: str,
        hosts: Sequence[str],
        days: int,
    ) -> None:
        raise NotImplementedError

    def valid(
        self,
        cert: Path,
        key: Path,
        ca_cert: Path,
        common_name: str,
        hosts: Sequence[str],
        min_days: int,
    ) -> bool:
        raise NotImplementedError


def _backend(name: str | None) -> _Backend:
    if name not in (None, "cryptography", "openssl"):
        raise CertError(f"backend must be 'cryptography' or 'openssl', got {name!r}")
    if name in (None, "cryptography"):
        try:
            import cryptography  # noqa: F401
        except ImportError:
            if name is not None:
                raise CertError("the Python package 'cryptography' is not installed") from None
        else:
            return _Cryptography()
    if shutil.which("openssl") is None:
        raise CertError("neither the Python package 'cryptography' nor 'openssl' is available")
    return _Openssl()


class _Cryptography(_Backend):
    name = "cryptography"

    def make_ca(self, cert: Path, key: Path, common_name: str, days: int) -> None:
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes
        from cryptography.x509.oid import NameOID

        private = self._new_key()
        name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)])
        public = private.public_key()
        built = (
            self._builder(name, name, public, days)
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(self._usage(ca=True), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(public), critical=False)
            .sign(private, hashes.SHA256())
        )
        self._save(cert, key, built, private)

    def issue(self, cert, key, ca_cert, ca_key, common_name, hosts, days) -> None:
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

        ca = x509.load_pem_x509_certificate(ca_cert.read_bytes())
        signer = serialization.load_pem_private_key(ca_key.read_bytes(), password=None)
        private = self._new_key()
        public = private.public_key()
        subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)])
        names: list[x509.GeneralName] = []
        for host in hosts:
            try:
                names.append(x509.IPAddress(ipaddress.ip_address(host)))
            except ValueError:
                names.append(x509.DNSName(host))
        usages = [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
        built = (
            self._builder(subject, ca.subject, public, days)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(self._usage(ca=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage(usages), critical=False)
            .add_extension(x509.SubjectAlternativeName(names), critical=False)
            .add_extension(
                x509.AuthorityKeyIdentifier.from_issuer_public_key(signer.public_key()),  # type: ignore[arg-type]
                critical=False,
            )
            .sign(signer, hashes.SHA256())  # type: ignore[arg-type]
        )
        self._save(cert, key, built, private)

    def valid(self, cert, key, ca_cert, common_name, hosts, min_days) -> bool:
        from cryptography import x509
        from cryptography.exceptions import InvalidSignature
        from cryptography.hazmat.primitives import serialization
        from cryptography.x509.oid import NameOID

        try:
            ca = x509.load_pem_x509_certificate(ca_cert.read_bytes())
            mine = x509.load_pem_x509_certificate(cert.read_bytes())
            private = serialization.load_pem_private_key(key.read_bytes(), password=None)
            mine.verify_directly_issued_by(ca)
            names = mine.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
            sans = mine.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        except (ValueError, TypeError, OSError, x509.ExtensionNotFound, InvalidSignature) as exc:
            log.info("%s: issuing again (%s)", cert.name, str(exc) or type(exc).__name__)
            return False
        have = {str(n.value) for n in sans}
        left = mine.not_valid_after_utc - datetime.datetime.now(datetime.UTC)
        return (
            [n.value for n in names] == [common_name]
            and set(hosts) <= have
            and left >= datetime.timedelta(days=min_days)
            and mine.public_key() == private.public_key()
        )

    @staticmethod
    def _new_key():
        from cryptography.hazmat.primitives.asymmetric import ec

        return ec.generate_private_key(ec.SECP256R1())

    @staticmethod
    def _builder(subject, issuer, public, days):
        from cryptography import x509

        now = datetime.datetime.now(datetime.UTC)
        return (
            x509.CertificateBuilder()
            .subject_name(subject)
            .issuer_name(issuer)
            .public_key(public)
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5))  # clocks differ a little
            .not_valid_after(now + datetime.timedelta(days=days))
        )

    @staticmethod
    def _usage(*, ca: bool):
        from cryptography import x509

        return x509.KeyUsage(
            digital_signature=True,
            content_commitment=False,
            key_encipherment=False,
            data_encipherment=False,
            key_agreement=False,
            key_cert_sign=ca,
            crl_sign=ca,
            encipher_only=False,
            decipher_only=False,
        )

    @staticmethod
    def _save(cert: Path, key: Path, built, private) -> None:
        from cryptography.hazmat.primitives import serialization

        _write_private(
            key,
            private.private_bytes(
                serialization.Encoding.PEM,
                serialization.PrivateFormat.PKCS8,
                serialization.NoEncryption(),
            ),
        )
        cert.write_bytes(built.public_bytes(serialization.Encoding.PEM))


class _Openssl(_Backend):
    """The same certificates made by the ``openssl`` program (1.1.1 or later)."""

    name = "openssl"
    _KEY = ("-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes")

    def make_ca(self, cert: Path, key: Path, common_name: str, days: int) -> None:
        with tempfile.TemporaryDirectory() as tmp:
            new_key = Path(tmp) / "key.pem"
            self._run(
                "req", "-x509", *self._KEY, "-keyout", new_key, "-out", cert,
                "-subj", _openssl_subject(common_name), "-days", days, "-sha256",
                "-addext", "basicConstraints=critical,CA:TRUE,pathlen:0",
                "-addext", "keyUsage=critical,digitalSignature,keyCertSign,cRLSign",
                "-addext", "subjectKeyIdentifier=hash",
            )  # fmt: skip
            _write_private(key, new_key.read_bytes())

    def issue(self, cert, key, ca_cert, ca_key, common_name, hosts, days) -> None:
        sans = ",".join(f"{_san_kind(h)}:{h}" for h in hosts)
        extensions = (
            "basicConstraints=critical,CA:FALSE\n"
            "keyUsage=critical,digitalSignature\n"
            "extendedKeyUsage=serverAuth,clientAuth\n"
            f"subjectAltName={sans}\n"
            "authorityKeyIdentifier=keyid\n"
        )
        with tempfile.TemporaryDirectory() as tmp:
            t = Path(tmp)
            (t / "ext.cnf").write_text(extensions, encoding="ascii")
            self._run(
                "req", "-new", *self._KEY, "-keyout", t / "key.pem", "-out", t / "req.csr",
                "-subj", _openssl_subject(common_name),
            )  # fmt: skip
            self._run(
                "x509", "-req", "-in", t / "req.csr", "-CA", ca_cert, "-CAkey", ca_key,
                "-CAcreateserial", "-CAserial", t / "ca.srl", "-out", cert, "-days", days,
                "-sha256", "-extfile", t / "ext.cnf",
            )  # fmt: skip
            _write_private(key, (t / "key.pem").read_bytes())

    def valid(self, cert, key, ca_cert, common_name, hosts, min_days) -> bool:
        try:
            self._run("verify", "-CAfile", ca_cert, cert)
            self._run("x509", "-in", cert, "-noout", "-checkend", min_days * 86400)
            # sep_multiline alone prints each name entry unescaped: "    CN=observer/south".
            subject = self._run(
                "x509", "-in", cert, "-noout", "-subject", "-nameopt", "sep_multiline"
            )
            alt = self._run("x509", "-in", cert, "-noout", "-ext", "subjectAltName")
            mine = self._run("x509", "-in", cert, "-noout", "-pubkey")
            theirs = self._run("pkey", "-in", key, "-pubout")
        except CertError as exc:
            log.info("%s: issuing again (%s)", cert.name, exc)
            return False
        names = [line.strip() for line in subject.splitlines()[1:] if line.strip()]
        sans = {part.strip().partition(":")[2] for part in alt.splitlines()[-1].split(",")}
        return names == [f"CN={common_name}"] and set(hosts) <= sans and mine == theirs

    @staticmethod
    def _run(*args: object) -> str:
        argv = ["openssl", *map(str, args)]
        done = subprocess.run(argv, capture_output=True, text=True, check=False)
        if done.returncode != 0:
            raise CertError(f"openssl {args[0]} failed: {done.stderr.strip()[:300]}")
        return done.stdout


def _openssl_subject(common_name: str) -> str:
    """``/CN=...`` with the characters that openssl's -subj parses escaped."""
    escaped = "".join(f"\\{c}" if c in "/+,=\\" else c for c in common_name)
    return f"/CN={escaped}"


def _san_kind(host: str) -> str:
    try:
        ipaddress.ip_address(host)
    except ValueError:
        return "DNS"
    return "IP"
