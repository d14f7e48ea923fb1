"""``negdamp deploy``: the Zenoh configurations of a lab — a router with TLS, mutual
authentication (mTLS), user/password and access control, and one client configuration per ground
station and per device (deploy/README.md, step by step).

Access control (Zenoh 1.10, ``default_permission: deny``; every message type and direction is
granted explicitly, since Zenoh checks each one separately and denies *silently*). Each role gets
what it needs and nothing more:

- a ground station reads everything under ``negdamp/**`` (every device's telemetry, status,
  events and configuration), puts β and mode commands (``negdamp/*/cmd/**``) and tuner windows,
  and holds the liveliness tokens of its own sessions (``negdamp/_station/<id>/alive/<epoch>``)
  and of its advanced subscribers;
- a device puts only its own telemetry, status and events, answers only queries on its own keys
  (its configuration, and the advanced publisher's cache, which replies on the data keys
  themselves), holds only its own tokens, and hears only its own commands and the stations'
  tokens: it may not subscribe to, or query, another device's data;
- the router itself has no rights: a client presenting the router's certificate gets nothing. With
  ``--accept-links`` (several sites) a router linking to this one — the router's certificate
  *and* the router's user name and password — is trusted to carry ``negdamp/**`` between sites;
  with ``--link-to`` the router this one links to is trusted by its certificate alone (Zenoh's
  user names go from the connecting side to the accepting one only), so on such a site the
  router's key is as much a secret as a station's. Each router enforces the rules on its own
  clients.

A subject is an identity's certificate common name *and* its user name (Zenoh ANDs the two): a
stolen password alone, or a certificate alone, gets nothing. Certificates come from
``deploy/certs/make_certs.sh``.
"""

from __future__ import annotations

import argparse
import json
import secrets
import sys
from pathlib import Path
from typing import Any

from shared.errors import NegdampError
from shared.keys import ROOT, STATION_SEGMENT, check_id

ADV = f"{ROOT}/**/@adv/**"
"""Zenoh's advanced publisher/subscriber internals (caches, presence, heartbeats) live under
``<key>/@adv/…``, which ``negdamp/**`` does not match."""
CONNECT_TIMEOUT_MS = 10_000
"""A client retries its router for this long at start (a device booting before the router)."""


def _rule(rid: str, flows: list[str], messages: list[str], key_exprs: list[str]) -> dict[str, Any]:
    return {
        "id": rid,
        "permission": "allow",
        "flows": flows,
        "messages": messages,
        "key_exprs": key_exprs,
    }


_DECLARATIONS_OUT = [
    "declare_subscriber",
    "declare_queryable",
    "declare_liveliness_subscriber",
    "liveliness_token",
]
"""Declarations a router tells a client about: with write-side filtering a client sends a put
only once it knows of a subscriber, so every client hears of the subscribers (no data in them)."""


def _common_rules() -> list[dict[str, Any]]:
    return [
        _rule("declarations_out", ["egress"], _DECLARATIONS_OUT, [f"{ROOT}/**", ADV]),
        # The stations' advanced subscribers query the devices' caches (history, recovery).
        _rule("cache_query_out", ["egress"], ["query", "liveliness_query"], [f"{ROOT}/**", ADV]),
        # Stations read everything.
        _rule(
            "station_read",
            ["ingress"],
            ["declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query"],
            [f"{ROOT}/**", ADV],
        ),
        _rule("station_hear", ["egress"], ["put", "delete", "reply"], [f"{ROOT}/**", ADV]),
        _rule(
            "station_put",
            ["ingress"],
            ["put", "delete"],
            [f"{ROOT}/*/cmd/**", f"{ROOT}/*/tuner/**"],
        ),
    ]


def _station(st: str) -> tuple[list[dict[str, Any]], dict[str, Any], dict[str, Any]]:
    token = _rule(
        f"tokens_{st}",
        ["ingress"],
        ["liveliness_token"],
        # its sessions, and the presence of its advanced subscribers (telemetry, events)
        [f"{ROOT}/{STATION_SEGMENT}/{st}/alive/*", f"{ROOT}/*/*/@adv/sub/**"],
    )
    subject = {"id": f"station_{st}", "cert_common_names": [st], "usernames": [st]}
    rules = ["declarations_out", "cache_query_out", "station_read", "station_hear", "station_put"]
    policy = {
        "id": f"policy_station_{st}",
        "subjects": [subject["id"]],
        "rules": [*rules, token["id"]],
    }
    return [token], subject, policy


def _device(dev: str) -> tuple[list[dict[str, Any]], dict[str, Any], dict[str, Any]]:
    own = f"{ROOT}/{dev}"
    data = [f"{own}/telemetry", f"{own}/status", f"{own}/events"]
    caches = [f"{own}/telemetry/@adv/**", f"{own}/events/@adv/**"]
    rules = [
        # Its data, and its advanced publishers' heartbeats.
        _rule(f"put_{dev}", ["ingress"], ["put"], [*data, *caches]),
        # Its configuration queryable and its caches, which answer on the data keys themselves.
        _rule(f"queryables_{dev}", ["ingress"], ["declare_queryable"], [f"{own}/config", *caches]),
        _rule(
            f"reply_{dev}",
            ["ingress"],
            ["reply"],
            [f"{own}/config", f"{own}/telemetry", f"{own}/events", *caches],
        ),
        _rule(f"tokens_{dev}", ["ingress"], ["liveliness_token"], [f"{own}/alive", *caches]),
        # What it hears: its own commands and the stations' tokens; no other device's data.
        _rule(f"listen_{dev}", ["ingress"], ["declare_subscriber"], [f"{own}/cmd/**"]),
        _rule(
            f"watch_{dev}",
            ["ingress"],
            ["declare_liveliness_subscriber", "liveliness_query"],
            [f"{ROOT}/{STATION_SEGMENT}/**", *caches],
        ),
        _rule(f"hear_{dev}", ["egress"], ["put", "delete"], [f"{own}/cmd/**"]),
        _rule(f"station_tokens_{dev}", ["egress"], ["reply"], [f"{ROOT}/{STATION_SEGMENT}/**"]),
    ]
    subject = {"id": f"device_{dev}", "cert_common_names": [dev], "usernames": [dev]}
    names = ["declarations_out", "cache_query_out", *(r["id"] for r in rules)]
    policy = {"id": f"policy_device_{dev}", "subjects": [subject["id"]], "rules": names}
    return rules, subject, policy


def access_control(
    stations: list[str],
    devices: list[str],
    *,
    router_links: bool = False,
    links_out: bool = False,
) -> dict[str, Any]:
    """The router's access-control list (module docstring says who may do what)."""
    rules = _common_rules()
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for role_rules, subject, policy in [*map(_station, stations), *map(_device, devices)]:
        rules += role_rules
        subjects.append(subject)
        policies.append(policy)
    if router_links:
        everything = [
            "put",
            "delete",
            "declare_subscriber",
            "query",
            "reply",
            "declare_queryable",
            "liveliness_token",
            "declare_liveliness_subscriber",
            "liveliness_query",
        ]
        rules.append(_rule("router_link", ["ingress", "egress"], everything, [f"{ROOT}/**", ADV]))
        # A router linking to this one authenticates with the router's certificate and its user
        # name. The router this one links to (--link-to) presents its certificate only: user
        # names go from the connecting side to the accepting one.
        router = {"id": "routers", "cert_common_names": ["router"]}
        if not links_out:
            router["usernames"] = ["router"]
        subjects.append(router)
        policies.append({"id": "policy_routers", "subjects": ["routers"], "rules": ["router_link"]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def _users(path: Path, names: list[str]) -> dict[str, str]:
    """The user/password dictionary: kept if it exists (so that a second site's router shares
    it), new names get a random password."""
    users: dict[str, str] = {}
    if path.exists():
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as exc:
            raise NegdampError(f"--users {path}: {exc.strerror}") from None
        except UnicodeDecodeError as exc:
            raise NegdampError(
                f"--users {path}: not a text file of user:password lines (byte {exc.start})"
            ) from None
        for i, line in enumerate(text.splitlines(), start=1):
            if line.strip():
                name, sep, pw = line.partition(":")
                if not sep or not pw:
                    raise NegdampError(f"{path}: line {i} is not user:password")
                users[name] = pw
    for n in names:
        users.setdefault(n, secrets.token_urlsafe(18))
    return users


def router_config(
    certs: Path,
    users_file: Path,
    listen: str,
    link_to: list[str],
    stations: list[str],
    devices: list[str],
    router_password: str,
    *,
    router_links: bool = False,
) -> dict[str, Any]:
    return {
        "mode": "router",
        "listen": {"endpoints": [listen]},
        "connect": {"endpoints": link_to, "timeout_ms": -1} if link_to else {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {
            "link": {
                "tls": {
                    "root_ca_certificate": str(certs / "ca.pem"),
                    "listen_private_key": str(certs / "router.key"),
                    "listen_certificate": str(certs / "router.pem"),
                    "enable_mtls": True,
                    "connect_private_key": str(certs / "router.key"),
                    "connect_certificate": str(certs / "router.pem"),
                    "verify_name_on_connect": True,
                }
            },
            "auth": {
                "usrpwd": {
                    "user": "router",
                    "password": router_password,
                    "dictionary_file": str(users_file),
                }
            },
        },
        "access_control": access_control(
            stations, devices, router_links=router_links, links_out=bool(link_to)
        ),
    }


def client_config(certs: Path, name: str, password: str, router: str) -> dict[str, Any]:
    return {
        "mode": "client",
        "connect": {
            "endpoints": [router],
            "timeout_ms": CONNECT_TIMEOUT_MS,
            # After a drop, retry from 250 ms backing off to 1 s (the default: 1 s to 4 s).
            "retry": {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2},
        },
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {
            "link": {
                "tls": {
                    "root_ca_certificate": str(certs / "ca.pem"),
                    "connect_private_key": str(certs / f"{name}.key"),
                    "connect_certificate": str(certs / f"{name}.pem"),
                    "enable_mtls": True,
                    "verify_name_on_connect": True,
                }
            },
            "auth": {"usrpwd": {"user": name, "password": password}},
        },
    }


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, help="folder for the configurations")
    parser.add_argument(
        "--certs", required=True, help="the folder deploy/certs/make_certs.sh wrote"
    )
    parser.add_argument(
        "--certs-on-host",
        help="where the certificates will be on the machines (default: --certs, absolute)",
    )
    parser.add_argument(
        "--router",
        required=True,
        metavar="ENDPOINT",
        help="what clients connect to, e.g. tls/ground.lab:7447 (a name in the router's SAN)",
    )
    parser.add_argument("--listen", metavar="ENDPOINT", help="router listen endpoint")
    parser.add_argument("--station", action="append", default=[], metavar="ID", required=True)
    parser.add_argument("--device", action="append", default=[], metavar="ID", required=True)
    parser.add_argument(
        "--link-to",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="this router connects to another site's router (multi-site; repeatable)",
    )
    parser.add_argument(
        "--accept-links",
        action="store_true",
        help="other sites' routers may link to this one (multi-site: the site they --link-to)",
    )
    parser.add_argument(
        "--users",
        metavar="FILE",
        help="the user/password dictionary to use and extend (default OUT/users.txt); give a "
        "site's routers the same one",
    )
    parser.add_argument(
        "--router-name",
        default="router",
        help="file name of the router configuration (router → router.json5)",
    )


def _host_of(endpoint: str) -> str:
    """The host of a Zenoh endpoint ``proto/HOST:PORT`` (an IPv6 address in brackets)."""
    return endpoint.partition("/")[2].rpartition(":")[0]


def _check(args: argparse.Namespace) -> tuple[str, str]:
    """Refuse bad ids, a router endpoint that is not TLS and missing certificates; the router's
    host and port."""
    for kind, ids in (("station", args.station), ("device", args.device)):
        for i in ids:
            try:
                check_id(kind, i)
            except ValueError as exc:
                raise NegdampError(f"--{kind}: {exc}") from None
            if i in ("router", "ca"):
                raise NegdampError(f"{kind} id {i!r} is reserved (a certificate file name)")
    if set(args.station) & set(args.device):
        raise NegdampError("a station and a device cannot share an id")
    proto, host = args.router.partition("/")[0], _host_of(args.router)
    port = args.router.rpartition(":")[2]
    if proto != "tls" or not host or not port.isdigit():
        raise NegdampError(f"--router must be tls/HOST:PORT, got {args.router!r}")
    certs = Path(args.certs)
    missing = [
        n
        for n in ["ca", "router", *args.station, *args.device]
        if not (certs / f"{n}.pem").is_file() or (n != "ca" and not (certs / f"{n}.key").is_file())
    ]
    if missing:
        raise NegdampError(
            f"{certs}: no certificate for {', '.join(missing)} (deploy/certs/make_certs.sh)"
        )
    return host, port


def run(args: argparse.Namespace) -> int:
    router_host, port = _check(args)
    certs = Path(args.certs)
    router_links = bool(args.link_to) or args.accept_links
    try:
        from shared.ops.certs import check_certificates  # noqa: PLC0415 (the ground extras)
    except ModuleNotFoundError as exc:  # a device-only install: no cryptography
        if (exc.name or "").split(".")[0] != "cryptography":
            raise
        warnings = ["certificates not checked: install negdamp's ground extras (cryptography)"]
    else:
        warnings = check_certificates(
            certs,
            router_host,
            [*args.station, *args.device],
            router_links=router_links,
            link_hosts=tuple(_host_of(e) for e in args.link_to),
        )
    for warning in warnings:
        print(f"negdamp deploy: warning: {warning}", file=sys.stderr)
    on_host = Path(args.certs_on_host) if args.certs_on_host else certs.resolve()
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise NegdampError(f"cannot create {out}: {exc.strerror}") from None
    users_path = Path(args.users) if args.users else out / "users.txt"
    users = _users(users_path, ["router", *args.station, *args.device])
    users_path.write_text("".join(f"{u}:{p}\n" for u, p in users.items()))
    users_path.chmod(0o600)
    listen = args.listen or f"tls/0.0.0.0:{port}"
    files = {
        f"{args.router_name}.json5": router_config(
            on_host,
            # On the router host users.txt sits beside the certificates.
            on_host / "users.txt" if args.certs_on_host else users_path.resolve(),
            listen,
            args.link_to,
            args.station,
            args.device,
            users["router"],
            router_links=router_links,
        )
    }
    for name in [*args.station, *args.device]:
        kind = "station" if name in args.station else "device"
        files[f"{kind}-{name}.json5"] = client_config(on_host, name, users[name], args.router)
    import zenoh  # noqa: PLC0415 (validate what we write: Zenoh's own parser)

    for fname, cfg in files.items():
        text = json.dumps(cfg, indent=2) + "\n"
        try:
            zenoh.Config.from_json5(text)
        except zenoh.ZError as exc:  # a bug here, not the user's: say so plainly
            raise NegdampError(
                f"generated {fname} is not a valid Zenoh configuration: {exc}"
            ) from None
        path = out / fname
        path.write_text(text)
        path.chmod(0o600)  # passwords inside
    print(
        f"negdamp deploy: {', '.join(files)} and users.txt in {out} (router listens on {listen}; "
        f"clients connect to {args.router})",
        file=sys.stderr,
    )
    return 0
