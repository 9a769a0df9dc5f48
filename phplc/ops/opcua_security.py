"""Who may talk to the OPC UA server: the users file, the server's certificate, the client-certificate trust store.

Users live in a JSON file of their own, never in the config: a name, a role (``operator`` may write the setpoint,
the mode and the manual outputs; ``read-only`` may browse, read and subscribe) and either a salted scrypt hash of a
password or the SHA-256 fingerprint of an X.509 user certificate. ``phplc opcua-user add`` writes it (atomically,
mode 0600); the server re-reads it when it changes, so a new user needs no restart.

asyncua opens a session on an unsecured channel even when no ``None`` endpoint is offered (measured on 2.1.0: a
client that skips endpoint matching activates a password session over it). ``UserManager`` closes that: unless
``None`` is configured, a password or anonymous login is accepted only on a channel that carried a client
certificate, i.e. a signed and encrypted one.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import re
import secrets
import socket
import tempfile
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import structlog

Role = Literal["operator", "read-only"]
ROLES: tuple[Role, ...] = ("operator", "read-only")
#: The role of an anonymous session (only when ``opcua.allow_anonymous``).
ANONYMOUS = "(anonymous)"
FILE_VERSION = 1
_NAME = re.compile(r"^[A-Za-z0-9_.@-]{1,64}$")
# scrypt at n = 2^14, r = 8: 16 MiB and ~50 ms a check (RFC 7914's interactive figure); the parameters are stored
# with each hash, so raising them later keeps old entries valid.
_SCRYPT = {"n": 2**14, "r": 8, "p": 1}
_DKLEN = 32


class UsersFileError(ValueError):
    """The users file is unreadable or malformed: the message names the file and the entry."""


@dataclass(frozen=True, slots=True)
class UserEntry:
    name: str
    role: Role
    password: Mapping[str, Any] | None = None  # {"kdf": "scrypt", "n", "r", "p", "salt", "hash"} (hex)
    certificate_sha256: str | None = None  # hex of the DER's SHA-256

    def check_password(self, password: str) -> bool:
        p = self.password
        if p is None:
            return False
        salt = bytes.fromhex(p["salt"])
        got = hashlib.scrypt(password.encode(), salt=salt, n=p["n"], r=p["r"], p=p["p"], dklen=_DKLEN, maxmem=2**26)
        return hmac.compare_digest(got, bytes.fromhex(p["hash"]))

    def as_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"role": self.role}
        if self.password is not None:
            out["password"] = dict(self.password)
        if self.certificate_sha256 is not None:
            out["certificate_sha256"] = self.certificate_sha256
        return out


def hash_password(password: str) -> dict[str, Any]:
    """A fresh salt and the scrypt hash of ``password``, with the parameters that verify it."""
    if not password:
        raise ValueError("empty password")
    salt = secrets.token_bytes(16)
    digest = hashlib.scrypt(password.encode(), salt=salt, dklen=_DKLEN, maxmem=2**26, **_SCRYPT)
    return {"kdf": "scrypt", **_SCRYPT, "salt": salt.hex(), "hash": digest.hex()}


def certificate_fingerprint(der: bytes) -> str:
    return hashlib.sha256(der).hexdigest()


def check_name(name: str) -> str:
    if not _NAME.match(name):
        raise ValueError(f"user name {name!r}: 1–64 of letters, digits and _ . @ -")
    return name


def read_users(path: Path) -> dict[str, UserEntry]:
    """The users of ``path`` (missing file: none)."""
    if not path.exists():
        return {}
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise UsersFileError(f"{path}: {exc}") from exc
    if not isinstance(doc, dict) or doc.get("version") != FILE_VERSION or not isinstance(doc.get("users"), dict):
        raise UsersFileError(f"{path}: not a phplc OPC UA users file (version {FILE_VERSION})")
    users: dict[str, UserEntry] = {}
    for name, e in doc["users"].items():
        where = f"{path}: users.{name}"
        if not isinstance(e, dict) or e.get("role") not in ROLES:
            raise UsersFileError(f"{where}.role: one of {', '.join(ROLES)}")
        pw, fp = e.get("password"), e.get("certificate_sha256")
        if pw is None and fp is None:
            raise UsersFileError(f"{where}: needs a password or a certificate_sha256")
        if pw is not None and (
            not isinstance(pw, dict) or pw.get("kdf") != "scrypt" or not {"n", "r", "p", "salt", "hash"} <= set(pw)
        ):
            raise UsersFileError(f"{where}.password: not a scrypt entry")
        users[name] = UserEntry(name, e["role"], pw, fp)
    return users


def write_users(path: Path, users: Mapping[str, UserEntry]) -> None:
    """Replace ``path`` atomically, readable by its owner only."""
    path.parent.mkdir(parents=True, exist_ok=True)
    doc = {"version": FILE_VERSION, "users": {n: u.as_json() for n, u in sorted(users.items())}}
    fd, tmp = tempfile.mkstemp(prefix=".users-", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            json.dump(doc, f, indent=2)
            f.write("\n")
        os.chmod(tmp, 0o600)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def add_user(
    path: Path, name: str, role: Role, *, password: str | None = None, certificate_der: bytes | None = None
) -> UserEntry:
    """Add or replace a user (a password, a certificate, or both)."""
    check_name(name)
    if password is None and certificate_der is None:
        raise ValueError("a user needs a password or a certificate")
    users = read_users(path)
    entry = UserEntry(
        name,
        role,
        None if password is None else hash_password(password),
        None if certificate_der is None else certificate_fingerprint(certificate_der),
    )
    users[name] = entry
    write_users(path, users)
    return entry


class UserManager:
    """asyncua's user manager: logins against the users file (re-read when it changes) and the channel's security.

    Returns asyncua ``User(role=User, name=...)``; the phplc role is looked up by name (``role_of``) at each write.
    """

    def __init__(self, path: Path, *, allow_anonymous: bool, allow_unsecured: bool) -> None:
        self.path = path
        self.allow_anonymous = allow_anonymous
        self.allow_unsecured = allow_unsecured
        self.log = structlog.get_logger("phplc.opcua")
        self._users: dict[str, UserEntry] = {}
        self._stamp: tuple[int, int] | None = None
        self.refused = 0
        self.on_refused: Callable[[], None] | None = None  # the server's process counts refusals in shared memory
        self.reload()

    def reload(self) -> None:
        """Re-read the file if it changed (mtime and size); a broken file keeps the users last read, logged."""
        try:
            st = self.path.stat()
            stamp = (st.st_mtime_ns, st.st_size)
        except FileNotFoundError:
            stamp = (0, 0)
        if stamp == self._stamp:
            return
        try:
            self._users = read_users(self.path)
        except UsersFileError as exc:
            self.log.error("opcua_users_file_invalid", error=str(exc))
            return
        self._stamp = stamp
        self.log.info("opcua_users_loaded", path=str(self.path), users=len(self._users))

    @property
    def users(self) -> Mapping[str, UserEntry]:
        return self._users

    def role_of(self, name: str | None) -> Role | None:
        if name == ANONYMOUS:
            return "read-only"
        self.reload()
        entry = self._users.get(name or "")
        return None if entry is None else entry.role

    def get_user(
        self, iserver: Any, username: str | None = None, password: str | None = None, certificate: Any = None
    ) -> Any:
        """``certificate``: for a password or anonymous token the channel's client certificate (empty on an
        unsecured channel), for an X.509 token the user's, its signature already verified by asyncua."""
        from asyncua.crypto.permission_rules import User, UserRole

        self.reload()
        cert = bytes(certificate or b"")
        if username is not None:
            if not cert and not self.allow_unsecured:
                return self._refuse("password on an unsecured channel", username)
            entry = self._users.get(username)
            if entry is None or not entry.check_password(password or ""):
                return self._refuse("bad user name or password", username)
            return User(role=UserRole.User, name=entry.name)
        if cert:
            fp = certificate_fingerprint(cert)
            for entry in self._users.values():
                if entry.certificate_sha256 is not None and hmac.compare_digest(entry.certificate_sha256, fp):
                    return User(role=UserRole.User, name=entry.name)
        if self.allow_anonymous and (cert or self.allow_unsecured):
            return User(role=UserRole.User, name=ANONYMOUS)
        return self._refuse("no user for this certificate" if cert else "anonymous", None)

    def _refuse(self, why: str, user: str | None) -> None:
        self.refused += 1
        if self.on_refused is not None:
            self.on_refused()
        self.log.warning("opcua_login_refused", reason=why, user=user)
        return None


# -- certificates -------------------------------------------------------------------------------------------------
def ensure_server_certificate(state_dir: Path, application_uri: str, common_name: str) -> tuple[Path, Path]:
    """The server's certificate (DER) and key (PEM, 0600) in ``state_dir``, generated self-signed if absent.

    Kept across restarts: clients trust it by its thumbprint, so a new one would make every client re-trust."""
    from asyncua.crypto import cert_gen
    from cryptography import x509
    from cryptography.hazmat.primitives.serialization import Encoding
    from cryptography.x509.oid import ExtendedKeyUsageOID

    cert_path, key_path = state_dir / "server-cert.der", state_dir / "server-key.pem"
    if cert_path.exists() and key_path.exists():
        return cert_path, key_path
    state_dir.mkdir(parents=True, exist_ok=True, mode=0o700)
    key = cert_gen.generate_private_key()
    host = socket.gethostname()
    cert = cert_gen.generate_self_signed_app_certificate(
        key,
        common_name,
        {"organizationName": "phplc"},
        [x509.UniformResourceIdentifier(application_uri), x509.DNSName(host)],
        extended=[ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH],
        days=3650,
    )
    fd = os.open(key_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(cert_gen.dump_private_key_as_pem(key))
    cert_path.write_bytes(cert.public_bytes(Encoding.DER))
    structlog.get_logger("phplc.opcua").info(
        "opcua_server_certificate_generated", path=str(cert_path), sha1=cert.fingerprint(_sha1()).hex()
    )
    return cert_path, key_path


def _sha1() -> Any:
    from cryptography.hazmat.primitives import hashes

    return hashes.SHA1()  # the OPC UA thumbprint is the certificate's SHA-1


class TrustedClients:
    """asyncua's certificate validator over a trust directory: time, URI, key usage, trusted (directly or by a CA
    in the directory), not revoked (CRLs in ``<trust_dir>/../crl``). Re-loads the directory when it changes, and
    copies a refused certificate into ``rejected_dir`` so that trusting it is one ``mv``."""

    def __init__(self, trust_dir: Path, crl_dir: Path, rejected_dir: Path) -> None:
        from asyncua.crypto.truststore import TrustStore
        from asyncua.crypto.validator import CertificateValidator, CertificateValidatorOptions

        for d in (trust_dir, crl_dir, rejected_dir):
            d.mkdir(parents=True, exist_ok=True, mode=0o700)
        self.trust_dir, self.crl_dir, self.rejected_dir = trust_dir, crl_dir, rejected_dir
        self.store = TrustStore([trust_dir], [crl_dir])
        opts = CertificateValidatorOptions.TRUSTED_VALIDATION | CertificateValidatorOptions.PEER_CLIENT
        self.validator = CertificateValidator(opts, self.store)
        self._stamp: tuple[int, int] | None = None
        self.refused = 0
        self.on_refused: Callable[[], None] | None = None
        self.log = structlog.get_logger("phplc.opcua")

    def _dir_stamp(self) -> tuple[int, int]:
        return (self.trust_dir.stat().st_mtime_ns, self.crl_dir.stat().st_mtime_ns)

    async def __call__(self, cert: Any, app_description: Any) -> None:
        from asyncua.common.utils import ServiceError
        from cryptography.hazmat.primitives.serialization import Encoding

        stamp = self._dir_stamp()
        if stamp != self._stamp:
            await self.store.load()
            self._stamp = stamp
        try:
            await self.validator.validate(cert, app_description)
        except ServiceError as exc:
            self.refused += 1
            if self.on_refused is not None:
                self.on_refused()
            der = cert.public_bytes(Encoding.DER)
            thumb = cert.fingerprint(_sha1()).hex()
            kept = self.rejected_dir / f"{_safe(app_description.ApplicationUri)}-{thumb[:16]}.der"
            if not kept.exists() and len(os.listdir(self.rejected_dir)) < 100:  # bounded: a scanner cannot fill it
                kept.write_bytes(der)
            self.log.warning(
                "opcua_client_certificate_refused",
                code=hex(exc.code),
                application_uri=app_description.ApplicationUri,
                sha1=thumb,
                kept=str(kept),
            )
            raise


def _safe(uri: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", uri or "unknown")[:60]
