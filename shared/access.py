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
import fcntl
import json
import logging
import os
import secrets
import stat
import sys
import threading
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


def router_json(cell: str, listen: list[str], dictionary_file: Path | str) -> dict:
    """The router's whole Zenoh configuration (compose writes it as router.json5 for zenohd)."""
    return {
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        "connect": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"auth": {"usrpwd": {"dictionary_file": str(dictionary_file)}}},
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
    path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
    with open(path.with_name(path.name + ".lock"), "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        have = read_credentials(path) if path.exists() else {}
        missing = [u for u in users if u not in have]
        if missing:
            have.update({u: secrets.token_urlsafe(24) for u in missing})
            _write_private(path, "".join(f"{u}:{p}\n" for u, p in have.items()))
            log.info("generated bus passwords for %s in %s", ", ".join(missing), path)
    return have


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


# -- the router -------------------------------------------------------------------------------


class Router:
    """A Zenoh router session that admits only the users of ``dictionary`` and enforces
    :func:`acl` for ``cell``; it lives as long as its holders (see :meth:`acquire`)."""

    _shared: dict[tuple[str, ...], tuple[Router, int]] = {}
    _lock = threading.Lock()

    def __init__(self, cell: str, listen: list[str], dictionary: Path):
        import zenoh

        read_credentials(dictionary)  # a clear error now, rather than a router that admits nobody
        conf = zenoh.Config.from_json5(json.dumps(router_json(cell, listen, dictionary)))
        try:
            self.session = zenoh.open(conf)
        except Exception as exc:  # zenoh raises ZError; its message says which endpoint failed
            raise AccessError(f"the bus router cannot listen on {', '.join(listen)}: {exc}") from None
        self.listen = list(listen)

    @classmethod
    def acquire(cls, cell: str, listen: list[str], dictionary: Path) -> Router:
        """The router of this process on ``listen``, opened by the first caller: two launchers of
        one run (``handover run`` has one for the loop, one for the replay) share it."""
        key = (cell, *listen)
        with cls._lock:
            router, n = cls._shared.get(key, (None, 0))
            if router is None:
                router = cls(cell, listen, dictionary)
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


def write_compose_keys(out: Path, cell: str, listen: str = "tcp/0.0.0.0:7447", owner: tuple[int, int] | None = None) -> None:
    """What compose's ``bus-keys`` job writes: ``out/router/{credentials,router.json5}`` for zenohd
    and ``out/<user>/password`` for each user (each service's folder is its own volume, so a
    container sees its own password only). Existing passwords are kept."""
    router = out / "router"
    router.mkdir(parents=True, exist_ok=True)
    creds = ensure_credentials(router / "credentials")
    conf = router_json(cell, [listen], "/keys/credentials")
    _write_private(router / "router.json5", json.dumps(conf, indent=2) + "\n")
    for user, pw in creds.items():
        if (out / user).is_dir():
            _write_private(out / user / "password", pw + "\n", owner)


def main(argv: list[str] | None = None) -> int:
    """``python -m handover.shared.access compose --out DIR``: compose's key job;
    ``python -m handover.shared.access acl``: print the generated ACL."""
    p = argparse.ArgumentParser(prog="python -m handover.shared.access", description=main.__doc__)
    sub = p.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("compose", help="write the router's configuration and every user's password")
    c.add_argument("--out", type=Path, required=True)
    c.add_argument("--owner", help="uid:gid that owns the users' password files (the image's user)")
    sub.add_parser("acl", help="print the access-control list of this cell")
    args = p.parse_args(argv)
    cell = Settings().cell
    try:
        if args.cmd == "acl":
            print(json.dumps(acl(cell), indent=2))
            return 0
        owner = tuple(int(x) for x in args.owner.split(":")) if args.owner else None
        write_compose_keys(args.out, cell, owner=owner)  # type: ignore[arg-type]
    except (AccessError, OSError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"bus keys for cell {cell} in {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
