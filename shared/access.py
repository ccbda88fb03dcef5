"""Who may say what on the bus: credentials, the access-control list, and the router enforcing them.

The threat (issue 13): anyone who reached a service's endpoint could drive the arm, clear an
e-stop, answer the planner's queryable or forge heartbeats. Two Zenoh mechanisms close it:

- **User/password authentication** (``transport/auth/usrpwd``): a connection whose opener does
  not present a user and password found in the accepting side's ``dictionary_file`` is refused
  during the handshake, so a peer without credentials can neither publish nor read.
- **Access control** (``access_control``): the accepting side matches each authenticated
  connection to its username and filters every message, ingress and egress, by kind and key.

Why a router and not the peer mesh: usrpwd authenticates only the side that *opens* a
connection. The accepting side knows the opener's username; the opener learns nothing about
who accepted (its ACL logs "did not match any configured ACL subject" and applies the default
permission). In a mesh every pair has one opener, so with a deny-by-default ACL on each peer
half of every pair's traffic is dropped, and with allow-by-default the opener trusts whoever
listens on the port. So one router accepts every connection -- each service opens one to it, as
its own user -- and holds the dictionary and the ACL: in compose the ``zenohd`` container, in
``handover up`` a router session inside the launcher. Services listen nowhere.

**TLS** (``tls/`` endpoints, on by default; ``bus.tls=false`` for plain ``tcp/``): usrpwd is
one-way, so before TLS a service could not tell the router from any process that held its port
first (a stale or hostile one, which would then read every password-authenticated session's
traffic and could feed it forged state). Now the router presents a certificate signed by a
private CA (:func:`ensure_tls`: generated on first use beside the credentials, every file mode
600, the router's certificate for ``localhost`` and ``127.0.0.1``, in compose ``zenohd`` too),
and every session verifies it with that CA (``bus.root_ca_file``) before it sends its password:
a router without the CA's certificate is refused, and the bus is encrypted on the wire. TLS
authenticates the router only (no client certificates): the services still prove who they are
with usrpwd, inside the TLS link, and the ACL matches them by username exactly as over tcp.

The ACL is generated from the topic table (:data:`handover.shared.topics.TOPICS`, its
``publishers`` and ``askers``), never written by hand: deny by default; every user may
subscribe to, query the liveliness of and receive anything of its cell; each user may put only
on the topics that name it, its own heartbeat and its own liveliness token; only the planner
may serve ``planner/plan``, only the tasker and the CLI may ask it. The ROS 2 bridge
(``ros_bridge``) puts nothing of the cell but its heartbeat: it may put only the rmw_zenoh keys of
:data:`handover.shared.ros2.ROS_TOPICS` and declare only its own node's ROS 2 liveliness tokens,
which every user may read (ROS 2 tools join as ``cli``).
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import json
import logging
import os
import secrets
import stat
import sys
import threading
from dataclasses import dataclass
from pathlib import Path

from handover.shared import topics
from handover.shared.settings import BusSettings, Settings

log = logging.getLogger("handover.access")

ROS_BRIDGE = "ros_bridge"
"""The bus user of services/ros_bridge: reads the cell, puts only its ROS 2 keys (handover.shared.ros2)."""
USERS: tuple[str, ...] = (*topics.ALL_SERVICES, topics.CLI)
"""Every bus user: one per service (franka too, which stands in for robot_sim), and the command line."""

_READ = ("declare_subscriber", "declare_liveliness_subscriber", "liveliness_query")
"""What every authenticated user may ask of its cell (listening is not steering)."""
_ALL = ("put", "delete", "declare_subscriber", "query", "reply", "declare_queryable", "liveliness_token",
        "declare_liveliness_subscriber", "liveliness_query")
"""Every message kind Zenoh's ACL filters."""


class AccessError(ValueError):
    """A credential is missing, unreadable or malformed; the message says which and how to fix it."""


# -- the access-control list ------------------------------------------------------------------


def grants(cell: str) -> dict[str, dict[str, list[str]]]:
    """What each user may send into the bus: ``{user: {message kind: [key expressions]}}``,
    from the topic table alone. Reading (delivery to a user) is granted to every user apart."""
    out: dict[str, dict[str, set[str]]] = {u: {} for u in USERS}

    def grant(user: str, kind: str, key: str) -> None:
        out[user].setdefault(kind, set()).add(key)

    for t in topics.TOPICS:
        if t.per_service:
            for s in topics.ALL_SERVICES:
                grant(s, "put", t.key(cell, s))
        elif t.reply is not None:
            for s in t.publishers:
                grant(s, "declare_queryable", t.key(cell))
                grant(s, "reply", t.key(cell))
            for s in t.askers:
                grant(s, "query", t.key(cell))
        else:
            for s in t.publishers:
                grant(s, "put", t.key(cell))
    for s in topics.ALL_SERVICES:
        grant(s, "liveliness_token", topics.alive_key(cell, s))
    from handover.shared import ros2  # the ROS 2 view's keys (lazy: only the ACL needs them)

    for t in ros2.ROS_TOPICS:  # the bridge: its ROS 2 topics in any domain, its node's tokens, nothing else
        grant(ROS_BRIDGE, "put", t.key("*"))
    grant(ROS_BRIDGE, "liveliness_token", ros2.token_keys(cell))
    return {u: {k: sorted(v) for k, v in kinds.items()} for u, kinds in out.items()}


def ros_read_keys() -> list[str]:
    """What every user may subscribe to and receive of the ROS 2 view: the bridge's topics in any
    domain, and rmw_zenoh's discovery tokens (ROS 2 tools join as ``cli``; docs/ros2.md)."""
    from handover.shared import ros2

    return [*(t.key("*") for t in ros2.ROS_TOPICS), f"{ros2.ADMIN_SPACE}/**"]


def acl(cell: str) -> dict:
    """The ``access_control`` section of the router's Zenoh configuration for ``cell``."""
    everything = [f"{topics.ROOT}/{cell}/**", *ros_read_keys()]
    rules = [
        {"id": "read", "messages": list(_READ), "flows": ["ingress"], "permission": "allow", "key_exprs": everything},
        # what the router forwards to a user: only what some user was allowed to send in
        {"id": "deliver", "messages": list(_ALL), "flows": ["egress"], "permission": "allow", "key_exprs": everything},
    ]
    subjects = [{"id": "users", "usernames": list(USERS)}]
    policies = [{"id": "everyone", "rules": ["read", "deliver"], "subjects": ["users"]}]
    for user, kinds in grants(cell).items():
        names = []
        for kind, keys in sorted(kinds.items()):
            names.append(f"{user}:{kind}")
            rules.append({"id": names[-1], "messages": [kind], "flows": ["ingress"], "permission": "allow", "key_exprs": keys})
        subjects.append({"id": f"user:{user}", "usernames": [user]})
        if names:
            policies.append({"id": f"own:{user}", "rules": names, "subjects": [f"user:{user}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def router_json(cell: str, listen: list[str], dictionary_file: Path | str,
                tls: tuple[Path | str, Path | str] | None = None) -> dict:
    """The router's whole Zenoh configuration (compose writes it as router.json5 for zenohd).
    ``tls``: the router's (certificate, private key), for its ``tls/...`` endpoints."""
    transport: dict = {"auth": {"usrpwd": {"dictionary_file": str(dictionary_file)}}}
    if tls is not None:
        transport["link"] = {"tls": {"listen_certificate": str(tls[0]), "listen_private_key": str(tls[1])}}
    return {
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        "connect": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": transport,
        "access_control": acl(cell),
    }


# -- credentials ------------------------------------------------------------------------------


def credentials_path(settings: Settings) -> Path:
    """``bus.credentials_file``, else ``<cache_root>/bus/credentials``."""
    return Path(settings.bus.credentials_file or settings.cache_root() / "bus" / "credentials")


def read_credentials(path: Path) -> dict[str, str]:
    """The ``user:password`` lines of ``path`` (Zenoh's dictionary format). Refuses a file that
    others may read, and names the line that does not parse."""
    try:
        mode = stat.S_IMODE(path.stat().st_mode)
        text = path.read_text()
    except OSError as exc:
        raise AccessError(f"cannot read the bus credentials {path}: {exc.strerror}") from None
    if mode & 0o077:
        raise AccessError(f"the bus credentials {path} are readable by others (mode {mode:o}): chmod 600 {path}")
    out = {}
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        user, sep, pw = line.partition(":")
        if not sep or not user or not pw:
            raise AccessError(f"the bus credentials {path}, line {n}: expected user:password")
        out[user] = pw
    return out


def ensure_credentials(path: Path, users: tuple[str, ...] = USERS) -> dict[str, str]:
    """The credentials in ``path``, after generating a password for each of ``users`` it lacks
    (the file and its folder are created private: 600 and 700). Safe when several processes
    start at once: they take a lock, and the file is replaced whole."""
    with _locked(path):
        have = read_credentials(path) if path.exists() else {}
        missing = [u for u in users if u not in have]
        if missing:
            have.update({u: secrets.token_urlsafe(24) for u in missing})
            _write_private(path, "".join(f"{u}:{p}\n" for u, p in have.items()))
            log.info("generated bus passwords for %s in %s", ", ".join(missing), path)
    return have


@contextlib.contextmanager
def _locked(path: Path):
    """Hold ``<path>.lock`` (its folder created private, 700) while ``path`` is read and written:
    several processes starting at once generate a file once."""
    path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
    with open(path.with_name(path.name + ".lock"), "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        yield


def _write_private(path: Path, text: str, owner: tuple[int, int] | None = None) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    if owner is not None:
        os.chown(tmp, *owner)
    os.replace(tmp, path)


def password(bus: BusSettings) -> str | None:
    """The password of ``bus.user``: ``bus.password``, else the first line of ``bus.password_file``;
    None when no user is set. A user without a password is an AccessError that says what to set."""
    if bus.user is None:
        return None
    if bus.password:
        return bus.password
    if bus.password_file is None:
        raise AccessError(f"bus user {bus.user!r} has no password: set HANDOVER_BUS__PASSWORD or HANDOVER_BUS__PASSWORD_FILE")
    try:
        pw = bus.password_file.read_text().strip()
    except OSError as exc:
        raise AccessError(f"cannot read bus.password_file {bus.password_file}: {exc.strerror}") from None
    if not pw:
        raise AccessError(f"bus.password_file {bus.password_file} is empty")
    return pw


def usrpwd(bus: BusSettings) -> dict | None:
    """The ``transport/auth/usrpwd`` section of a session's configuration, or None (no user)."""
    pw = password(bus)
    return None if pw is None else {"user": bus.user, "password": pw}


def as_user(settings: Settings, user: str) -> Settings:
    """``settings`` authenticated as ``user`` with its password from the credentials file
    (generated on first use); settings that already name a user are returned as they are."""
    if settings.bus.user is not None:
        return settings
    pw = ensure_credentials(credentials_path(settings))[user]
    return settings.model_copy(update={"bus": settings.bus.model_copy(update={"user": user, "password": pw})})


# -- TLS: a private CA and the router's certificate --------------------------------------------


ROUTER_HOSTS: tuple[str, ...] = ("localhost", "127.0.0.1")
"""The names the router's certificate holds for ``handover up`` (compose adds ``zenohd``)."""
_CA_DAYS, _CERT_DAYS, _RENEW_DAYS = 3650, 825, 30


@dataclass(frozen=True)
class TlsFiles:
    """The router's TLS material, kept beside the credentials: the private CA (``ca.pem``, which
    every session verifies the router with, and ``ca.key``, kept to reissue the router's
    certificate under the same CA) and the router's certificate and key (``router.pem``,
    ``router.key``). Every file is private (600), like the credentials."""

    ca: Path
    ca_key: Path
    cert: Path
    key: Path

    @classmethod
    def beside(cls, credentials: Path) -> TlsFiles:
        d = credentials.parent
        return cls(d / "ca.pem", d / "ca.key", d / "router.pem", d / "router.key")


def tls_files(settings: Settings) -> TlsFiles:
    """Where ``handover up`` keeps its CA and router certificate: beside :func:`credentials_path`."""
    return TlsFiles.beside(credentials_path(settings))


def ensure_tls(files: TlsFiles, hosts: tuple[str, ...] = ROUTER_HOSTS) -> TlsFiles:
    """``files``, after generating what is missing (on first use): a private CA, and a router
    certificate it signs for ``hosts`` (DNS names or IP addresses). A router certificate that
    lacks one of ``hosts``, is not the CA's, or expires within 30 days is reissued under the same
    CA, so sessions that trust ``ca.pem`` keep trusting the router. A file that exists but does not
    parse, or that others may read, is an AccessError naming it (nothing is overwritten then).
    Takes the same kind of lock as :func:`ensure_credentials`."""
    with _locked(files.ca):
        ca = _load_pair(files.ca, files.ca_key)
        if ca is None:
            ca = _new_ca()
            _write_pair(files.ca, files.ca_key, *ca)
            log.info("generated the bus's private CA in %s", files.ca)
        router = _load_pair(files.cert, files.key)
        if router is None or not _fits(router[0], ca[0], hosts):
            router = _new_router_cert(ca, hosts)
            _write_pair(files.cert, files.key, *router)
            log.info("issued the bus router's certificate for %s in %s", ", ".join(hosts), files.cert)
    return files


def check_tls(files: TlsFiles) -> None:
    """AccessError naming the first of the router's files that is missing, unreadable, readable
    by others or malformed, or a certificate its CA did not sign (before a router starts)."""
    ca = _load_pair(files.ca, None, required=True)
    router = _load_pair(files.cert, files.key, required=True)
    assert ca is not None and router is not None
    if not _signed_by(router[0], ca[0]):
        raise AccessError(f"the bus router's certificate {files.cert} is not signed by {files.ca}: remove {files.cert} to reissue it")


def _load_pair(cert_path: Path, key_path: Path | None, required: bool = False):
    """(certificate, key) from PEM files, None when either is missing (and not ``required``)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization

    paths = [p for p in (cert_path, key_path) if p is not None]
    if not required and not all(p.exists() for p in paths):
        return None
    out = []
    for p in paths:
        try:
            mode = stat.S_IMODE(p.stat().st_mode)
            data = p.read_bytes()
        except OSError as exc:
            raise AccessError(f"cannot read the bus TLS file {p}: {exc.strerror}") from None
        if p == key_path and mode & 0o077:
            raise AccessError(f"the bus TLS key {p} is readable by others (mode {mode:o}): chmod 600 {p}")
        try:
            out.append(serialization.load_pem_private_key(data, None) if p == key_path else x509.load_pem_x509_certificate(data))
        except (ValueError, TypeError) as exc:
            raise AccessError(f"the bus TLS file {p} is not a PEM {'private key' if p == key_path else 'certificate'} "
                              f"({exc}): remove it to have it generated again") from None
    if key_path is None:
        return out[0], None
    cert, key = out
    if _spki(cert.public_key()) != _spki(key.public_key()):
        raise AccessError(f"the bus TLS key {key_path} does not belong to the certificate {cert_path}: remove both to have them generated again")
    return cert, key


def _spki(public_key) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return public_key.public_bytes(serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo)


def _signed_by(cert, ca) -> bool:
    from cryptography.exceptions import InvalidSignature

    try:
        cert.verify_directly_issued_by(ca)
        return True
    except (InvalidSignature, ValueError, TypeError):  # a bad signature, another issuer, another kind of key
        return False


def _fits(cert, ca, hosts: tuple[str, ...]) -> bool:
    """The router certificate is the CA's, names every one of ``hosts`` and is valid for a while yet."""
    import datetime

    from cryptography import x509

    if not _signed_by(cert, ca):
        return False
    if cert.not_valid_after_utc - datetime.datetime.now(datetime.UTC) < datetime.timedelta(days=_RENEW_DAYS):
        return False
    try:
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except x509.ExtensionNotFound:
        return False
    have = {str(n) for n in san.get_values_for_type(x509.DNSName)} | {str(a) for a in san.get_values_for_type(x509.IPAddress)}
    return set(hosts) <= have


def _new_ca():
    from cryptography import x509
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, f"handover bus CA {secrets.token_hex(4)}")])
    ski = x509.SubjectKeyIdentifier.from_public_key(key.public_key())
    builder = (_cert_builder(name, name, key.public_key(), _CA_DAYS)
               .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
               .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False, key_encipherment=False,
                                            data_encipherment=False, key_agreement=False, key_cert_sign=True, crl_sign=True,
                                            encipher_only=False, decipher_only=False), critical=True)
               .add_extension(ski, critical=False))
    return _sign(builder, key), key


def _new_router_cert(ca, hosts: tuple[str, ...]):
    import ipaddress

    from cryptography import x509
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    ca_cert, ca_key = ca
    key = ec.generate_private_key(ec.SECP256R1())
    names: list[x509.GeneralName] = []
    for h in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            names.append(x509.DNSName(h))
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, hosts[0])])
    builder = (_cert_builder(subject, ca_cert.subject, key.public_key(), _CERT_DAYS)
               .add_extension(x509.SubjectAlternativeName(names), critical=False)
               .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
               .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                                            data_encipherment=False, key_agreement=False, key_cert_sign=False, crl_sign=False,
                                            encipher_only=False, decipher_only=False), critical=True)
               .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
               .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False))
    return _sign(builder, ca_key), key


def _cert_builder(subject, issuer, public_key, days: int):
    import datetime

    from cryptography import x509

    now = datetime.datetime.now(datetime.UTC)
    return (x509.CertificateBuilder().subject_name(subject).issuer_name(issuer).public_key(public_key)
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(hours=1)).not_valid_after(now + datetime.timedelta(days=days)))


def _sign(builder, key):
    from cryptography.hazmat.primitives import hashes

    return builder.sign(key, hashes.SHA256())


def _write_pair(cert_path: Path, key_path: Path, cert, key) -> None:
    from cryptography.hazmat.primitives import serialization

    _write_private(key_path, key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                               serialization.NoEncryption()).decode())
    _write_private(cert_path, cert.public_bytes(serialization.Encoding.PEM).decode())


# -- the router -------------------------------------------------------------------------------


class Router:
    """A Zenoh router session that admits only the users of ``dictionary`` and enforces
    :func:`acl` for ``cell``; it lives as long as its holders (see :meth:`acquire`). With ``tls``
    its ``tls/...`` endpoints present the router certificate of those files."""

    _shared: dict[tuple[str, ...], tuple[Router, int]] = {}
    _lock = threading.Lock()

    def __init__(self, cell: str, listen: list[str], dictionary: Path, tls: TlsFiles | None = None):
        import zenoh

        read_credentials(dictionary)  # a clear error now, rather than a router that admits nobody
        if tls is not None:
            check_tls(tls)  # ... or one whose TLS handshake fails for every client
        conf = zenoh.Config.from_json5(json.dumps(router_json(cell, listen, dictionary, None if tls is None else (tls.cert, tls.key))))
        try:
            self.session = zenoh.open(conf)
        except Exception as exc:  # zenoh raises ZError; its message says which endpoint failed
            raise AccessError(f"the bus router cannot listen on {', '.join(listen)}: {exc}") from None
        self.listen = list(listen)

    @classmethod
    def acquire(cls, cell: str, listen: list[str], dictionary: Path, tls: TlsFiles | None = None) -> Router:
        """The router of this process on ``listen``, opened by the first caller: two launchers of
        one run (``handover run`` has one for the loop, one for the replay) share it."""
        key = (cell, *listen)
        with cls._lock:
            router, n = cls._shared.get(key, (None, 0))
            if router is None:
                router = cls(cell, listen, dictionary, tls)
            cls._shared[key] = (router, n + 1)
            return router

    def release(self) -> None:
        """Drop one hold; the last one closes the session."""
        with Router._lock:
            for key, (router, n) in list(Router._shared.items()):
                if router is self:
                    if n > 1:
                        Router._shared[key] = (router, n - 1)
                        return
                    del Router._shared[key]
            self.close()

    def close(self) -> None:
        try:
            self.session.close()
        except Exception:  # already closed
            pass


# -- compose ----------------------------------------------------------------------------------


COMPOSE_HOSTS: tuple[str, ...] = ("zenohd", *ROUTER_HOSTS)
"""The names zenohd's certificate holds: its compose hostname, and the host's loopback (its published port)."""


def write_compose_keys(out: Path, cell: str, listen: str = "tls/0.0.0.0:7447", owner: tuple[int, int] | None = None) -> None:
    """What compose's ``bus-keys`` job writes: ``out/router/{credentials,router.json5}`` for zenohd,
    with a ``tls/`` ``listen`` its CA and certificate (:class:`TlsFiles`, for :data:`COMPOSE_HOSTS`),
    and ``out/<user>/password`` (plus ``ca.pem``, the CA to verify zenohd with) for each user (each
    service's folder is its own volume, so a container sees its own password only). Existing
    passwords, CA and certificate are kept."""
    router = out / "router"
    router.mkdir(parents=True, exist_ok=True)
    creds = ensure_credentials(router / "credentials")
    tls = ensure_tls(TlsFiles.beside(router / "credentials"), COMPOSE_HOSTS) if listen.startswith("tls/") else None
    conf = router_json(cell, [listen], "/keys/credentials", None if tls is None else ("/keys/router.pem", "/keys/router.key"))
    _write_private(router / "router.json5", json.dumps(conf, indent=2) + "\n")
    ca = None if tls is None else tls.ca.read_text()
    for user, pw in creds.items():
        if (out / user).is_dir():
            _write_private(out / user / "password", pw + "\n", owner)
            if ca is not None:
                _write_private(out / user / "ca.pem", ca, owner)


def main(argv: list[str] | None = None) -> int:
    """``python -m handover.shared.access compose --out DIR``: compose's key job;
    ``python -m handover.shared.access acl``: print the generated ACL."""
    p = argparse.ArgumentParser(prog="python -m handover.shared.access", description=main.__doc__)
    sub = p.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("compose", help="write the router's configuration and every user's password")
    c.add_argument("--out", type=Path, required=True)
    c.add_argument("--owner", help="uid:gid that owns the users' password files (the image's user)")
    c.add_argument("--listen", default="tls/0.0.0.0:7447", help="zenohd's endpoint; a tls/ one gets the CA and certificate (default %(default)s)")
    sub.add_parser("acl", help="print the access-control list of this cell")
    args = p.parse_args(argv)
    cell = Settings().cell
    try:
        if args.cmd == "acl":
            print(json.dumps(acl(cell), indent=2))
            return 0
        owner = tuple(int(x) for x in args.owner.split(":")) if args.owner else None
        write_compose_keys(args.out, cell, args.listen, owner=owner)  # type: ignore[arg-type]
    except (AccessError, OSError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"bus keys for cell {cell} in {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
