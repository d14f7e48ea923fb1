"""``negdamp command DEVICE MODE``: send a mode command (stop, transparent, adaptive, fixed,
clear_fault) to a device, and wait until its status shows the effect.

A device accepts commands only from a ground-station *session* whose liveliness token it sees
(docs/architecture.md#wire): this command is such a session for its few seconds. It declares its
token (``negdamp/_station/<station id>/alive/<epoch>``), waits until the device's status lists its
epoch (which also proves the routes to the device are up), then sends the command at Zenoh's
real-time priority and re-sends it (a new ``seq`` each time) until the status confirms it.

Its station id is the identity of ``--zenoh-config`` (the user name a deployment's client file
carries: ``negdamp deploy`` writes one per station) or ``--station-id`` (default ``operator``);
under access control only a station's identity may hold a token and command.

β is the tuner's to send (or the configured fixed β); ``--beta`` sends one all the same (e.g. for
a bench test without a tuner), and waits until the device's β target shows it.
"""

from __future__ import annotations

import argparse
import sys
import time

import zenoh

from shared import argtypes as types
from shared import keys, protocol
from shared.config import ControllerConfig, ZenohConfig
from shared.errors import NegdampError
from shared.transport import (
    add_zenoh_arguments,
    config_identity,
    open_session,
    zenoh_from_args,
)

EXPECTED_STATE = {
    "stop": "idle",
    "transparent": "idle",
    "adaptive": "assisting",
    "fixed": "assisting",
    "clear_fault": "idle",
}
BETA_MIN, BETA_MAX = ControllerConfig().beta_min, ControllerConfig().beta_max
"""The β a command may carry: the controller's default bounds, [1.0, 2.5] N·m·s/rad (paper §II-B,
docs/architecture.md#control-law); a device refuses a β outside its own configured bounds."""
RESEND_S = 0.25
"""Until confirmed, the command is sent again this often (each with a new seq)."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("device", help="device id")
    parser.add_argument(
        "mode",
        nargs="?",
        choices=sorted(EXPECTED_STATE),
        help="mode command (default: none, with --beta)",
    )
    parser.add_argument(
        "--beta",
        type=types.number(ge=BETA_MIN, le=BETA_MAX, unit="N·m·s/rad", why="the paper's β bounds"),
        help=f"send this β (adaptive mode), in [{BETA_MIN:g}, {BETA_MAX:g}] N·m·s/rad",
    )
    parser.add_argument(
        "--timeout",
        type=types.number(gt=0.0, unit="s"),
        default=5.0,
        help="seconds to wait (default 5)",
    )
    parser.add_argument(
        "--station-id",
        help="the station identity to command as (default: that of --zenoh-config, else "
        "'operator')",
    )
    add_zenoh_arguments(parser)


def _station_id(args: argparse.Namespace, zcfg: ZenohConfig) -> str:
    ident = config_identity(zcfg)
    if args.station_id and ident and args.station_id != ident:
        raise NegdampError(
            f"--station-id {args.station_id!r} is not the identity of {zcfg.config_file} "
            f"({ident!r}): the router would deny its token and commands"
        )
    return keys.check_id("station id", args.station_id or ident or "operator")


def _messages(args: argparse.Namespace, epoch: int, seq: int) -> list[tuple[str, bytes]]:
    now = time.monotonic()
    out = []
    if args.mode is not None:
        mode = protocol.ModeCommand(
            seq=seq, t_mono_s=now, epoch=epoch, mode=protocol.Mode(args.mode)
        )
        out.append((keys.cmd_mode(args.device), protocol.MODE_COMMAND.encode(mode)))
    if args.beta is not None:
        beta = protocol.BetaCommand(seq=seq, t_mono_s=now, epoch=epoch, beta=args.beta)
        out.append((keys.cmd_beta(args.device), protocol.BETA_COMMAND.encode(beta)))
    return out


def _confirmed(args: argparse.Namespace, st: protocol.Status, accepted0: int) -> bool:
    """The status shows the command's effect, and was made after the device accepted something
    new (a status from before — fixed mode is "assisting" too — confirms nothing)."""
    if st.commands_accepted <= accepted0:
        return False
    if args.mode is not None:
        if st.state != EXPECTED_STATE[args.mode]:
            return False
        if args.mode in ("adaptive", "fixed", "transparent") and st.mode != args.mode:
            return False
    return args.beta is None or abs(st.beta_target - args.beta) < 1e-9


def run(args: argparse.Namespace) -> int:
    try:
        keys.check_id("device", args.device)
    except ValueError as exc:
        raise NegdampError(str(exc)) from None
    if args.mode is None and args.beta is None:
        raise NegdampError("nothing to send: give a mode (stop, transparent, …) or --beta B")
    if args.beta is not None and args.mode not in (None, "adaptive"):
        raise NegdampError(
            f"--beta is a β for adaptive mode: a device in {args.mode} mode does not apply it "
            "(fixed mode runs its configured fixed β); give `adaptive --beta B`, or --beta alone"
        )
    zcfg = zenoh_from_args(ZenohConfig(), args)
    try:
        station = _station_id(args, zcfg)
    except ValueError as exc:
        raise NegdampError(str(exc)) from None
    epoch = time.time_ns() // 1000
    session = open_session(zcfg)
    try:
        return _command(session, args, station, epoch)
    finally:
        session.close()


def _command(session: zenoh.Session, args: argparse.Namespace, station: str, epoch: int) -> int:
    status = session.declare_subscriber(keys.status(args.device), zenoh.handlers.RingChannel(64))
    token = session.liveliness().declare_token(keys.station_alive(station, epoch))
    pubs = {
        key: session.declare_publisher(key, priority=zenoh.Priority.REAL_TIME, express=True)
        for key, _ in _messages(args, epoch, 1)
    }
    seq, sent_at, seen, accepted0 = 0, -1.0, False, -1
    refused = 0
    deadline = time.monotonic() + args.timeout
    try:
        while time.monotonic() < deadline:
            s = status.try_recv()
            if s is None:
                time.sleep(0.01)
            else:
                try:
                    st = protocol.STATUS.decode(s.payload.to_bytes())
                except protocol.Rejected:
                    refused += 1  # not the device's status (malformed or forged): not read
                    continue
                if st.device_id != args.device:
                    refused += 1
                    continue
                if not seen and epoch in st.station_epochs:
                    seen, accepted0 = True, st.commands_accepted
                if seq and _confirmed(args, st, accepted0):
                    print(f"{args.device}: {st.state}, β target {st.beta_target:g}")
                    return 0
            if seen and time.monotonic() - sent_at >= RESEND_S:
                seq += 1
                sent_at = time.monotonic()
                for key, payload in _messages(args, epoch, seq):
                    pubs[key].put(payload)
    finally:
        for pub in pubs.values():
            pub.undeclare()
        token.undeclare()
        status.undeclare()
    why = (
        "the command was refused: see its status and events"
        if seen
        else "it never listed this session: not reachable, or this identity's liveliness token "
        "is denied"
    )
    if refused:
        why += f"; {refused} status messages on its key did not decode or named another device"
    print(
        f"negdamp command: {args.device} did not confirm within {args.timeout:g} s ({why})",
        file=sys.stderr,
    )
    return 1
