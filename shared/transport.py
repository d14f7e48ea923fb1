"""Opening Zenoh sessions from :class:`shared.config.ZenohConfig`, with errors one can act on."""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgspec
import zenoh
import zenoh.ext as ze

from shared.config import ZenohConfig, ZenohMode, convert
from shared.errors import NegdampError


def zenoh_config(cfg: ZenohConfig) -> zenoh.Config:
    """A ``zenoh.Config``: the file (if any) first, then mode, endpoints, scouting and shared
    memory on top."""
    if cfg.config_file:
        path = Path(cfg.config_file)
        if not path.is_file():
            raise NegdampError(f"Zenoh configuration {path}: no such file")
        try:
            zc = zenoh.Config.from_file(str(path))
        except zenoh.ZError as exc:
            raise NegdampError(f"Zenoh configuration {path}: {exc}") from None
    else:
        zc = zenoh.Config()
    # With a file, its mode and endpoints stand unless set here (command line or TOML).
    if cfg.mode is not None or not cfg.config_file:
        zc.insert_json5("mode", json.dumps((cfg.mode or ZenohMode.PEER).value))
    if cfg.listen:
        zc.insert_json5("listen/endpoints", json.dumps(cfg.listen))
    if cfg.connect:
        zc.insert_json5("connect/endpoints", json.dumps(cfg.connect))
    zc.insert_json5("scouting/multicast/enabled", json.dumps(cfg.multicast_scouting))
    zc.insert_json5("transport/shared_memory/enabled", json.dumps(cfg.shared_memory))
    return zc


def endpoints(cfg: ZenohConfig) -> tuple[list[str], list[str]]:
    """(listen, connect) as the session will use them: the command line's or TOML's, else the
    configuration file's (a list, or one per mode)."""
    full = zenoh_config(cfg) if cfg.config_file else None

    def of(given: list[str], key: str) -> list[str]:
        if given or full is None:
            return list(given)
        value = json.loads(full.get_json(key))
        if isinstance(value, dict):
            value = value.get((cfg.mode or ZenohMode.PEER).value, [])
        return [str(e) for e in value] if isinstance(value, list) else []

    return of(cfg.listen, "listen/endpoints"), of(cfg.connect, "connect/endpoints")


def config_identity(cfg: ZenohConfig) -> str | None:
    """The identity a Zenoh configuration file authenticates as (its user name: ``negdamp
    deploy`` writes one file per station and device, the user name being its id), or None."""
    if not cfg.config_file:
        return None
    user = json.loads(zenoh_config(cfg).get_json("transport/auth/usrpwd/user"))
    return user if isinstance(user, str) and user else None


def checked_identity(kind: str, given: str | None, default: str, cfg: ZenohConfig) -> str:
    """A process's id: the one its Zenoh configuration authenticates as, or the one ``given``
    (command line, TOML), or ``default``. Refused when given and different: under the
    deployment's access control that process's token and messages would be denied, silently."""
    ident = config_identity(cfg)
    if given is not None and ident is not None and given != ident:
        raise NegdampError(
            f"{kind} {given!r} is not the identity {cfg.config_file} authenticates as "
            f"({ident!r}): the router's access control would deny it; start it as {ident!r} "
            "(or without the id, which then comes from the file)"
        )
    return given or ident or default


LOG_LEVELS = ("error", "warn", "info", "debug", "trace")


CONNECTION_LOGS = ("zenoh_link_tls", "zenoh_transport::unicast::establishment::accept")
"""Where Zenoh 1.10 says who connected (a TLS peer's certificate name) and why it refused one: a
missing client certificate at warn, a wrong password only at debug. At ``warn`` and ``info``
these two are logged at debug: an operator sees every connection accepted and refused, with the
reason, and little else."""


def init_logging(level: str) -> None:
    """Zenoh's own log to this process's stderr at ``level`` (plus the connection logs above);
    ``RUST_LOG``, when set, wins. Without this Zenoh logs nothing at all, not even a refused TLS
    connection."""
    if level in ("warn", "info"):
        level = ",".join([level, *(f"{target}=debug" for target in CONNECTION_LOGS)])
    if not sys.stderr.isatty():  # a log file or a pipe: no colour codes (the Rust side's default)
        os.environ.setdefault("NO_COLOR", "1")
    zenoh.init_log_from_env_or(level)


def isolated_session() -> zenoh.Session:
    """A session that talks to nobody (a peer with no endpoint, no scouting): a put on it reaches
    its own subscribers before ``put`` returns. For measuring and testing one process's Zenoh
    path (``negdamp bench --only drain``, tests/device)."""
    zc = zenoh.Config()
    for key, value in {
        "mode": '"peer"',
        "scouting/multicast/enabled": "false",
        "listen/endpoints": "[]",
        "transport/shared_memory/enabled": "false",
    }.items():
        zc.insert_json5(key, value)
    return zenoh.open(zc)


def open_session(cfg: ZenohConfig) -> zenoh.Session:
    """Open the session or raise :class:`NegdampError` saying which endpoint failed."""
    try:
        return zenoh.open(zenoh_config(cfg))
    except zenoh.ZError as exc:
        listen, connect = endpoints(cfg)
        mode = json.loads(zenoh_config(cfg).get_json("mode"))
        where = ", ".join(connect if mode == "client" else listen + connect) or "default endpoints"
        raise NegdampError(
            f"cannot open a Zenoh {cfg.mode_name} session on {where}: {exc}"
        ) from None


def add_zenoh_arguments(parser: argparse.ArgumentParser) -> None:
    """``--listen``, ``--connect``, ``--zenoh-mode``, ``--zenoh-config`` (every process)."""
    g = parser.add_argument_group("zenoh")
    g.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="listen on this endpoint, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    g.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="connect to this endpoint (repeatable)",
    )
    g.add_argument("--zenoh-mode", choices=["peer", "client", "router"], help="default: peer")
    g.add_argument("--zenoh-config", metavar="FILE", help="a full Zenoh JSON5 configuration")
    g.add_argument(
        "--log-level",
        choices=LOG_LEVELS,
        default="warn",
        help="Zenoh's own log on stderr: connections refused and why (default warn; RUST_LOG "
        "overrides)",
    )


def zenoh_from_args(base: ZenohConfig, args: argparse.Namespace) -> ZenohConfig:
    """The Zenoh settings with the command line's over them; starts Zenoh's log at the
    command's ``--log-level`` (every process parses its Zenoh options here, once)."""
    init_logging(getattr(args, "log_level", "warn"))
    changes: dict[str, Any] = {}
    if args.listen:
        changes["listen"] = args.listen
    if args.connect:
        changes["connect"] = args.connect
    if args.zenoh_mode:
        changes["mode"] = args.zenoh_mode
    if args.zenoh_config:
        changes["config_file"] = args.zenoh_config
    data = msgspec.to_builtins(base) | changes
    return convert(data, ZenohConfig, source="command line")


def advanced_subscriber(session: zenoh.Session, key: str, handler: Any) -> Any:
    """Zenoh's advanced subscriber into ``handler`` (a ring channel, or a callback): the history
    of publishers that appear (or reappear after an outage) and recovery of missed samples,
    driven by their heartbeats."""
    return ze.declare_advanced_subscriber(
        session,
        key,
        handler,
        history=ze.HistoryConfig(detect_late_publishers=True),
        recovery=ze.RecoveryConfig(heartbeat=True, periodic_queries=None),
        subscriber_detection=True,
    )


NO_PEER_AFTER_S = 3.0
"""How long a session may be alone before :func:`warn_if_alone` says so: a peer on loopback
connects within ~0.5 s here, and the warning must come within 5 s (issue #17)."""


class PeerWatch:
    """Warns on stderr, ``after_s`` after it starts, if ``session`` still has no peer and no
    router (``session.info``): pointed at an endpoint where nothing runs, ``record`` records
    nothing and ``replay --to zenoh`` sends to no one, and both would say nothing (issue #17).
    :meth:`finish` at the end of a shorter run says it then; :meth:`cancel` says nothing more."""

    def __init__(
        self,
        session: zenoh.Session,
        what: str,
        where: str = "",
        after_s: float = NO_PEER_AFTER_S,
        warn: Callable[[str], None] | None = None,
        hint: str = "is the device running there?",
    ) -> None:
        self._session, self._what, self._where = session, what, where
        self._after_s, self._warn, self._hint = after_s, warn or _stderr, hint
        self._t0 = time.monotonic()
        self._timer = threading.Timer(after_s, self._check)
        self._timer.daemon = True
        self._timer.name = "negdamp-peer-check"
        self._timer.start()

    def _alone(self) -> bool:
        try:
            info = self._session.info
            return not list(info.peers_zid()) and not list(info.routers_zid())
        except zenoh.ZError:  # the session closed meanwhile
            return False

    def _check(self, during: str | None = None) -> None:
        if self._alone():
            at = f" on {self._where}" if self._where else ""
            when = during or f"after {self._after_s:g} s"
            self._warn(
                f"{self._what}: warning: no Zenoh peer or router reachable{at} {when}: "
                f"nothing is received or delivered until one is ({self._hint})"
            )

    def cancel(self) -> None:
        self._timer.cancel()

    def finish(self) -> None:
        """The run ends (before the session closes): one that ended before the check, alone,
        is said to have been (a 2 s record or an unpaced replay to no one)."""
        if self._timer.finished.is_set():  # the check ran (or was cancelled)
            return
        self._timer.cancel()
        self._check(f"during its {time.monotonic() - self._t0:.1f} s")


warn_if_alone = PeerWatch
"""Start a :class:`PeerWatch` of a session (the name its callers knew it by)."""


def _stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def endpoints_of(cfg: ZenohConfig) -> str:
    """The endpoints a session uses (:func:`endpoints`), for messages."""
    listen, connect = endpoints(cfg)
    return ", ".join(listen + connect) or "default endpoints (scouting)"


HEAD_TIMERS = 256
"""Pending retries of :class:`CachedHeads` at most (one per publisher seen in the last second)."""
HEAD_KEYS = 4096
"""Data keys :class:`CachedHeads` remembers the last fetch of (forgotten all at once beyond)."""


class CachedHeads:
    """The whole cache of every advanced publisher on ``key``, fetched when it is seen, into
    ``callback`` (one ``zenoh.Sample`` per cached sample, oldest first).

    Why: an advanced subscriber declared as its session's link comes up sometimes sends its
    history query before the routes to the publisher's cache exist; the first live sample then
    sets where that source starts and the history that comes later is dropped as older
    (docs/reliability.md's known limit, ros2/rmw_zenoh issue 976; reproduced here in 1 of 20
    joins under load). A publisher's liveliness token (``publisher_detection``) is seen only once
    routes to it exist, so a query sent then reaches its cache; a second one ``retry_s`` later
    covers a token seen ahead of the cache's queryable. The cache answers on
    ``<key>/@adv/pub/**`` with samples on the data key, hence ``ReplyKeyExpr.ANY`` (measured,
    zenoh 1.10). Samples also delivered live or by the advanced subscriber come twice: the
    caller drops duplicates (the recorder does, by content)."""

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        callback: Callable[[zenoh.Sample], None],
        retry_s: float = 1.0,
    ) -> None:
        self._session = session
        self._callback = callback
        self._retry_s = retry_s
        self._timers: list[threading.Timer] = []
        self._fetched: dict[str, float] = {}
        """Data key → when its head was last fetched (for at most one fetch per ``retry_s``)."""
        self._closed = False
        self._sub = session.liveliness().declare_subscriber(
            f"{key}/@adv/pub/**", self._on_token, history=True
        )

    def _on_token(self, token: zenoh.Sample) -> None:
        if token.kind != zenoh.SampleKind.PUT or self._closed:
            return
        data_key = str(token.key_expr).split("/@adv/", 1)[0]
        # Bounded whatever the tokens (a flapping or hostile peer): one fetch per data key per
        # retry_s (the retry covers a second publisher seen meanwhile), finished timers let go,
        # at most HEAD_TIMERS pending, at most HEAD_KEYS keys remembered.
        now = time.monotonic()
        last = self._fetched.get(data_key)
        if last is not None and now - last < self._retry_s:
            return
        if len(self._fetched) >= HEAD_KEYS:
            self._fetched.clear()
        self._fetched[data_key] = now
        self._fetch(data_key)
        self._timers = [t for t in self._timers if t.is_alive()]
        if len(self._timers) >= HEAD_TIMERS:
            return
        timer = threading.Timer(self._retry_s, self._fetch, (data_key,))
        timer.daemon = True
        self._timers.append(timer)
        timer.start()

    def _fetch(self, data_key: str) -> None:
        if self._closed:
            return
        with contextlib.suppress(zenoh.ZError):  # the session closing meanwhile
            self._session.get(
                f"{data_key}/@adv/pub/**",
                self._on_reply,
                target=zenoh.QueryTarget.ALL,
                consolidation=zenoh.ConsolidationMode.NONE,
                accept_replies=zenoh.ReplyKeyExpr.ANY,
                timeout=5.0,
            )

    def _on_reply(self, reply: zenoh.Reply) -> None:
        if reply.ok is not None and not self._closed:
            self._callback(reply.ok)

    def undeclare(self) -> None:
        self._closed = True
        for t in self._timers:
            t.cancel()
        self._sub.undeclare()
