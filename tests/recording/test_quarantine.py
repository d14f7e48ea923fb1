"""Hostile traffic in a recording costs nothing (issue #17): a real device and a recorder on
loopback while another session puts malformed, oversized and schema-violating payloads on every
``negdamp/**`` key. The recorder keeps every message, the bad ones on the quarantine channel; the
file passes an MCAP reader's validation (CRCs, and every message decodes with its channel's
struct); analyze and the three replays count the quarantined messages by key and reason and
refuse nothing."""

from __future__ import annotations

import base64
import json
import time
from collections import Counter
from pathlib import Path

import jsonschema
import msgspec
import pytest
import zenoh
from mcap.reader import make_reader

from ground_station.bench import samples
from ground_station.recording import quarantine
from ground_station.recording.recorder import McapSink, Recorder, _publish_time_ns
from shared import protocol
from shared.config import ZenohConfig
from shared.transport import open_session
from tests.conftest import negdamp
from tests.helpers.system import Proc, endpoint, free_port, processes, wait_for, wait_listening

DEVICE_KEYS = ("telemetry", "status", "events", "cmd/beta", "cmd/mode", "tuner/window")
OTHER_KEYS = ("negdamp/exo1/config", "negdamp/exo1/garbage", "negdamp/_station/evil/alive")


def _bad_payloads(kind: str | None, i: int) -> list[tuple[bytes, str]]:
    """(payload, the reason it must be quarantined for) — each unique (``i``)."""
    if kind is None:
        return [(b'{"v": 1, "seq": %d}' % i, quarantine.UNKNOWN_KEY)]
    limit = protocol.CODECS[kind].max_bytes
    return [
        (b'{"v": 1, "seq": %d, "t_mono_s": 1' % i, "malformed"),
        (b"\xff\xfe%d not json" % i, "malformed"),
        (b'{"pad": "%d' % i + b"x" * limit + b'"}', "too_large"),
        (b'{"v": 1, "seq": %d, "bogus": true, "t_mono_s": 1e999}' % i, "schema"),
        (b'{"v": 2, "seq": %d, "t_mono_s": 1.0}' % i, "unknown_version"),
        (
            b'{"v":1,"seq":%d,"t_mono_s":1.0,"epoch":1,"beta":-50.0,"device_id":"exo1"}' % i,
            "out_of_range" if kind == "cmd/beta" else "schema",
        ),
    ]


def _keys() -> list[tuple[str, str | None]]:
    return [(f"negdamp/exo1/{k}", k) for k in DEVICE_KEYS] + [(k, None) for k in OTHER_KEYS]


@pytest.fixture(scope="module")
def hostile_recording(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Counter[str]]:
    """A device's recording with every kind of bad payload on every key; (file, what was sent
    by key and reason)."""
    tmp = tmp_path_factory.mktemp("hostile")
    port = free_port()
    path = tmp / "hostile.mcap"
    sent: Counter[str] = Counter()
    with processes() as procs:
        procs.append(Proc(["device", "--listen", endpoint(port), "--duration", "30"], tmp / "d"))
        wait_listening(port)
        rec_session = open_session(ZenohConfig(connect=[endpoint(port)]))
        evil = open_session(ZenohConfig(connect=[endpoint(port)]))
        try:
            rec = Recorder(rec_session, path, {"software": "test"})
            pubs = {k: evil.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK)
                    for k, _ in _keys()}  # fmt: skip
            # Probe each key until the recorder has one (its routes are up), counting probes.
            for key, _ in _keys():
                n = [0]

                def probe(key: str = key, n: list[int] = n) -> bool:
                    n[0] += 1
                    pubs[key].put(b"probe %d" % n[0])
                    return rec.sink.quarantined.by_key().get(key) is not None

                wait_for(f"the recorder to hear {key}", probe, 15.0, 0.05)
                wait_for(f"all probes on {key}", lambda key=key, n=n: sum(  # type: ignore[misc]
                    rec.sink.quarantined.by_key().get(key, {}).values()) == n[0], 10.0)  # fmt: skip
                sent[key] += n[0]
            for i in range(3):
                for key, kind in _keys():
                    for payload, _ in _bad_payloads(kind, i):
                        pubs[key].put(payload)
                        sent[key] += 1
            wait_for("every bad message recorded",
                     lambda: rec.sink.quarantined.total == sum(sent.values()), 20.0)  # fmt: skip
            # Live telemetry on both sides of the attack, for the readers to analyse.
            wait_for("4 s of telemetry", lambda: rec.sink.messages - rec.sink.quarantined.total
                     > 250, 20.0)  # fmt: skip
            rec.close()
            assert rec.error is None
            for p in pubs.values():
                p.undeclare()
        finally:
            evil.close()
            rec_session.close()
    return path, sent


def _validate(path: Path) -> tuple[Counter[str], Counter[tuple[str, str]], int]:
    """An MCAP reader's check: CRCs, each channel's schema ours, every message valid against its
    channel's JSON Schema by an independent validator (the ``jsonschema`` package, not msgspec)
    and decoding with its channel's struct. (quarantined by key, quarantined by (key, reason),
    good messages)."""
    by_key: Counter[str] = Counter()
    by_reason: Counter[tuple[str, str]] = Counter()
    good = 0
    validators: dict[int, jsonschema.protocols.Validator] = {}
    with path.open("rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None
        for schema, channel, msg in reader.iter_messages():
            assert schema is not None
            assert schema.encoding == "jsonschema"
            assert channel.message_encoding == "json"
            if schema.id not in validators:
                document = json.loads(schema.data)
                cls = jsonschema.validators.validator_for(document)
                cls.check_schema(document)  # the schema itself is a valid JSON Schema
                validators[schema.id] = cls(document)
            validators[schema.id].validate(json.loads(msg.data))
            if channel.topic == quarantine.TOPIC:
                assert schema.name == quarantine.SCHEMA_NAME
                assert json.loads(schema.data) == json.loads(quarantine.schema_json())
                q = quarantine.decode(msg.data)
                raw = base64.b64decode(q.data_b64)
                assert len(raw) == min(q.size, quarantine.MAX_KEPT_BYTES)
                assert q.truncated == (q.size > quarantine.MAX_KEPT_BYTES)
                by_key[q.key] += 1
                by_reason[q.key, q.reason] += 1
                continue
            kind = protocol.kind_of(channel.topic)
            assert kind is not None, channel.topic
            codec = protocol.CODECS[kind]
            assert schema.name == f"negdamp.{codec.kind.__name__}"
            assert json.loads(schema.data) == codec.json_schema()
            codec.decode(msg.data)  # raises Rejected if any slipped through
            good += 1
    return by_key, by_reason, good


def test_the_recording_keeps_every_bad_message_and_stays_valid(
    hostile_recording: tuple[Path, Counter[str]],
) -> None:
    path, sent = hostile_recording
    by_key, by_reason, good = _validate(path)
    assert by_key == sent
    assert good > 250
    for key, kind in _keys():
        for _, reason in _bad_payloads(kind, 0):
            assert by_reason[key, reason] >= 3, (key, reason, by_reason)


def test_analyze_and_every_replay_count_the_quarantined_and_go_on(
    hostile_recording: tuple[Path, Counter[str]], tmp_path: Path
) -> None:
    path, sent = hostile_recording
    total = sum(sent.values())
    line = f"{total} messages skipped (quarantined or undecodable)"
    runs = {
        "analyze": ["analyze", str(path), "--out", str(tmp_path / "a"), "--json",
                    str(tmp_path / "analyze.json")],
        "resimulate": ["replay", str(path), "--resimulate", "--json", str(tmp_path / "re.json")],
        "rerun": ["replay", str(path), "--to", "rerun", "--rerun", "save",
                  str(tmp_path / "r.rrd"), "--json", str(tmp_path / "rerun.json")],
        "zenoh": ["replay", str(path), "--to", "zenoh", "--speed", "0", "--listen",
                  endpoint(free_port()), "--json", str(tmp_path / "zenoh.json")],
    }  # fmt: skip
    for name, args in runs.items():
        proc = negdamp(*args)
        assert proc.returncode == 0, (name, proc.stderr[-2000:])
        assert "Traceback" not in proc.stderr
        assert line in proc.stderr, (name, proc.stderr[-2000:])
        assert "negdamp/exo1/cmd/beta: malformed ×" in proc.stderr, name
    got = json.loads((tmp_path / "analyze.json").read_text())
    assert sum(sum(r.values()) for r in got["skipped"].values()) == total
    assert got["skipped"]["negdamp/exo1/cmd/beta"]["out_of_range"] == 3
    dev = got["devices"][0]
    assert sum(sum(r.values()) for r in dev["skipped"].values()) == sum(
        n for k, n in sent.items() if k.startswith("negdamp/exo1/")
    )
    assert "messages skipped" in (tmp_path / "a" / "report.html").read_text()
    for name in ("rerun", "zenoh"):
        skipped = json.loads((tmp_path / f"{name}.json").read_text())["skipped"]
        assert sum(sum(r.values()) for r in skipped.values()) == total, name


def test_an_older_recording_with_raw_bad_messages_is_read_with_them_skipped(
    tmp_path: Path,
) -> None:
    """Before the quarantine channel the recorder stored bad messages raw on their key's
    channel: readers skip and count them too."""
    from mcap.writer import Writer  # noqa: PLC0415

    path = tmp_path / "old.mcap"
    with path.open("wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("negdamp.BetaCommand", "jsonschema", b"{}")
        ch = w.register_channel("negdamp/exo1/cmd/beta", "json", sid)
        w.add_message(ch, 1, b'{"v": 1, "seq": 1, "t_mono_s": 1', 1)
        w.finish()
    proc = negdamp("analyze", str(path), "--out", str(tmp_path / "a"))
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert "1 messages skipped (quarantined or undecodable): negdamp/exo1/cmd/beta: malformed ×1" \
        in proc.stderr  # fmt: skip
    assert "no telemetry in this recording" in proc.stderr


def _raw_messages(path: Path) -> list[bytes]:
    with path.open("rb") as f:
        return [m.data for _, _, m in make_reader(f).iter_messages()]


def test_the_sink_quarantines_what_does_not_decode(tmp_path: Path) -> None:
    path = tmp_path / "s.mcap"
    sink = McapSink(path, {})
    big = b"x" * (quarantine.MAX_KEPT_BYTES + 10)
    assert not sink.write("negdamp/exo1/status", big, 1, 0)
    assert not sink.write("negdamp/exo1/cmd/beta", b'{"t_mono_s": 1e999}', 2, 0)
    sink.close()
    _by_key, by_reason, good = _validate(path)
    assert good == 0
    assert by_reason == {
        ("negdamp/exo1/status", "too_large"): 1,
        ("negdamp/exo1/cmd/beta", "out_of_range"): 1,
    }
    assert quarantine.decode(_raw_messages(path)[0]).truncated


def test_keys_beyond_the_channel_limit_are_kept_in_quarantine(tmp_path: Path) -> None:
    """A peer inventing device ids gets a channel per key up to the sink's limit (3 here, the
    quarantine's own apart, whenever it opened); messages on further keys, though they decode,
    go to the quarantine channel, whole (they are small), and keys that have a channel keep it."""
    path = tmp_path / "s.mcap"
    sink = McapSink(path, {})
    sink.max_channels = 3
    cmd = protocol.BETA_COMMAND.encode(protocol.BetaCommand(seq=1, t_mono_s=1.0, epoch=1, beta=1.5))
    assert not sink.write("negdamp/exo0/status", b"junk", 1, 0)  # the quarantine: not counted
    written = [sink.write(f"negdamp/exo{i}/cmd/beta", cmd, i + 2, 0) for i in range(5)]
    written.append(sink.write("negdamp/exo0/cmd/beta", cmd, 7, 0))
    sink.close()
    assert written == [True, True, True, False, False, True]
    _by_key, by_reason, good = _validate(path)
    assert good == 4  # exo0 twice, exo1, exo2
    assert by_reason == {
        **{(f"negdamp/exo{i}/cmd/beta", quarantine.TOO_MANY_KEYS): 1 for i in (3, 4)},
        ("negdamp/exo0/status", "malformed"): 1,
    }
    with path.open("rb") as f:
        kept = [
            quarantine.decode(m.data)
            for _, ch, m in make_reader(f).iter_messages()
            if ch.topic == quarantine.TOPIC
        ]
    assert [base64.b64decode(q.data_b64) for q in kept] == [b"junk", cmd, cmd]  # kept whole


def test_the_publish_time_read_from_the_decoded_message_is_the_byte_scan_s() -> None:
    """The recorder takes a valid message's publish time from the message it decoded to check it
    (no second pass over the bytes): the same ns as the scan of the bytes, which bad ones keep."""
    for kind, default in samples.by_kind().items():
        for t in (0.0, 1e-9, 3.25e-3, 12.345678901234567, 86399.99, 1e10):
            msg = msgspec.structs.replace(default, t_mono_s=t)
            payload = protocol.CODECS[kind].encode(msg)
            decoded, bad = quarantine.check(f"negdamp/exo1/{kind}", payload)
            assert bad is None
            assert decoded == msg
            assert _publish_time_ns(payload, decoded) == _publish_time_ns(payload), (kind, t)
            assert _publish_time_ns(payload, decoded) == int(t * 1e9)
    hostile = b'{"v": 1, "t_mono_s": 1e999}'
    decoded, bad = quarantine.check("negdamp/exo1/cmd/beta", hostile)
    assert decoded is None
    assert bad is not None
    assert _publish_time_ns(hostile, decoded) == 0  # out of MCAP's range: not a time


def test_a_demo_under_hostile_traffic_exits_0_with_its_report(tmp_path: Path) -> None:
    """The issue's case: another session on the demo's endpoint puts bad payloads on every key
    for the whole run; the demo still ends with its report, which counts them."""
    port = free_port()
    out = tmp_path / "demo"
    rounds = 0
    with processes() as procs:
        demo = Proc(["demo", "--duration", "10", "--endpoint", endpoint(port), "--rerun", "off",
                     "--no-truth", "--out", str(out)], tmp_path / "demo.log")  # fmt: skip
        procs.append(demo)
        wait_listening(port, 60.0)
        evil = open_session(ZenohConfig(connect=[endpoint(port)]))
        try:
            pubs = {k: evil.declare_publisher(k) for k, _ in _keys()}
            # Paced traffic for as long as the demo runs (bounded: 60 s).
            deadline = time.monotonic() + 60.0
            while demo.alive() and time.monotonic() < deadline:
                for key, kind in _keys():
                    for payload, _ in _bad_payloads(kind, rounds):
                        pubs[key].put(payload)
                rounds += 1
                time.sleep(0.1)
            for p in pubs.values():
                p.undeclare()
        finally:
            evil.close()
        code = demo.stop(60.0)
    assert code == 0, demo.output()[-3000:]
    assert rounds > 20
    page = (out / "analysis" / "report.html").read_text()
    assert "messages skipped (quarantined or undecodable)" in page
    assert "negdamp/exo1/cmd/beta: " in page
