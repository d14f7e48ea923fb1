"""What a hostile (or broken) peer can send the ground station, and what it costs: nothing but a
count and a log line (docs/reliability.md). Each case here once cost more: a batch whose columns
differ in length ended the session; a sample clock of 0 Hz or 10¹⁵ Hz, or one batch from the far
future, failed every later window; a status or event on one device's key naming another was
taken as the other's; a station token with an epoch above 2⁶³ − 1 made every device status
undecodable."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace

import msgspec
import pytest
import zenoh

from ground_station.bench import samples
from ground_station.recording.quarantine import MAX_TALLIED, OTHER_KEYS, Skipped
from ground_station.station.core import LoopRate
from ground_station.station.link import CONFIG_TIMEOUT_S, Station
from shared import keys, protocol
from shared.config import StationConfig, TunerConfig, ZenohConfig
from shared.errors import NegdampError
from shared.transport import HEAD_TIMERS, CachedHeads, open_session
from tests.helpers.system import endpoint, free_port, wait_for
from tests.station.test_late_join import _Payload, _Sample
from tests.station.test_station import Clock, Walker, batch, tuning_core, walk


@pytest.fixture
def station(tmp_path: Path) -> Iterator[Station]:
    """A station on a session of its own (no peer: samples are handed to it)."""
    session = open_session(ZenohConfig(listen=[endpoint(free_port())]))
    st = Station(StationConfig(), session, study_dir=tmp_path, out_dir=tmp_path, clock=Clock())
    try:
        yield st
    finally:
        st.close()
        session.close()


def _ragged(seq: int) -> bytes:
    d = msgspec.to_builtins(batch(seq))
    d["beta"] = d["beta"][:1]  # ten ticks, one β
    return msgspec.json.encode(d)


def test_a_batch_whose_columns_differ_is_refused_by_the_decoder() -> None:
    with pytest.raises(protocol.Rejected, match="`beta` has 1 samples, `t_s` 10") as exc:
        protocol.TELEMETRY.decode(_ragged(1))
    assert exc.value.reason is protocol.Reason.SCHEMA
    empty = msgspec.to_builtins(batch(1, n=1))
    for name in protocol.SAMPLE_FIELDS:
        empty[name] = []
    with pytest.raises(protocol.Rejected, match="at least one sample"):
        protocol.TELEMETRY.decode(msgspec.json.encode(empty))
    short_truth = msgspec.to_builtins(batch(1))
    short_truth["truth"] = {name: [0] * 9 for name in protocol.TRUTH_FIELDS}
    with pytest.raises(protocol.Rejected, match="truth"):
        protocol.TELEMETRY.decode(msgspec.json.encode(short_truth))


def test_a_ragged_batch_and_a_handler_that_raises_cost_the_session_nothing(
    station: Station,
) -> None:
    key = keys.telemetry("exo9")

    def live(payload: bytes) -> None:  # what poll does with a sample of the live subscriber
        station._handle(station.on_telemetry, _Sample(key, _Payload(payload)))

    live(protocol.TELEMETRY.encode(batch(1)))
    live(_ragged(2))
    assert station.rejected == {"schema": 1}
    assert station.tracks["exo9"].last_seq == 1
    # A message that still makes the core raise (a case no check foresaw) is dropped and
    # counted; the next is handled.
    real = station.core.telemetry
    calls = 0

    def once(b: protocol.TelemetryBatch) -> None:
        nonlocal calls
        calls += 1
        if calls == 1:
            raise IndexError("a case no check foresaw")
        real(b)

    station.core.telemetry = once  # type: ignore[method-assign]
    for seq in (2, 3):
        live(protocol.TELEMETRY.encode(batch(seq)))
    assert station.errors == 1
    assert station.summary()["errors"] == 1
    assert station.tracks["exo9"].last_seq == 3


def test_a_status_or_event_naming_another_device_is_refused(
    station: Station, tmp_path: Path
) -> None:
    st = samples.status(device_id="exo2")
    station.on_status(_Sample(keys.status("exo1"), _Payload(protocol.STATUS.encode(st))))  # type: ignore[arg-type]
    ev = protocol.Event(
        seq=1, t_mono_s=0.0, device_id="exo2", level="error", code="state", message="forged"
    )
    station.on_event(_Sample(keys.events("exo1"), _Payload(protocol.EVENT.encode(ev))))  # type: ignore[arg-type]
    assert station.rejected == {"wrong_device": 2}
    assert "exo2" not in station.tracks
    events = tmp_path / "events.jsonl"
    assert not events.exists() or b"forged" not in events.read_bytes()
    # The same messages on their own device's keys are taken.
    station.on_status(_Sample(keys.status("exo2"), _Payload(protocol.STATUS.encode(st))))  # type: ignore[arg-type]
    station.on_event(_Sample(keys.events("exo2"), _Payload(protocol.EVENT.encode(ev))))  # type: ignore[arg-type]
    assert station.rejected == {"wrong_device": 2}
    assert station.tracks["exo2"].last_status == st


@pytest.mark.parametrize(
    ("spacing_s", "hz"),
    [(0.002, 500.0), (0.001, 1000.0), (5e-324, None), (1e-12, None), (10.0, None)],
)
def test_a_sample_clock_no_device_can_run_at_leaves_the_rate_unknown(
    spacing_s: float, hz: float | None
) -> None:
    rate = LoopRate()
    b = batch(1)
    rate.add(msgspec.structs.replace(b, t_s=[i * spacing_s for i in range(len(b))]))
    assert rate.hz == hz


def test_one_batch_from_the_far_future_does_not_fail_the_windows_after_it(
    tmp_path: Path,
) -> None:
    """A batch whose device clock claims 10¹⁰ s (in range for the wire, from a forger or a
    broken clock) once made every later batch look 10¹⁰ s held up: each window failed as an
    outage for the rest of the session. Now it sets no yardstick alone."""
    core, out, clock = tuning_core(tmp_path)
    dev = Walker(500.0)
    try:
        core.device_config(dev.device_id, 500.0)
        first = dev.batch(clock)
        core.telemetry(msgspec.structs.replace(first, t_mono_s=1e10))
        walk(core, out, dev, clock, 20.0)
        tr = core.tracks[dev.device_id]
        assert tr.late_batches == 0
        assert tr.windows_scored >= 4
        assert "telemetry outage" not in tr.failed_reasons
    finally:
        core.close()


@pytest.mark.parametrize(
    ("epoch", "session"),
    [
        ("123", ("s1", 123)),
        ("9223372036854775807", ("s1", 2**63 - 1)),
        ("9223372036854775808", None),  # above the protocol's Count: no status could list it
        ("9999999999999999999", None),
        ("12²", None),  # str.isdigit() is True, int() refuses it
        ("١٢٣", None),  # Arabic-Indic digits: int() would read 123
        ("", None),
    ],
)
def test_a_station_token_s_epoch_is_ascii_digits_within_the_protocol(
    epoch: str, session: tuple[str, int] | None
) -> None:
    assert keys.station_session(f"negdamp/_station/s1/alive/{epoch}") == session


def test_invented_device_ids_beyond_max_devices_are_ignored_and_counted(tmp_path: Path) -> None:
    """Each device a station follows has a study, open files and memory: ids invented on an open
    network (one status each) once opened a study apiece until the station ran out of file
    descriptors. Beyond ``max_devices`` a new id is ignored and counted; the followed go on."""
    session = open_session(ZenohConfig(listen=[endpoint(free_port())]))
    cfg = msgspec.structs.replace(StationConfig(), max_devices=2)
    st = Station(cfg, session, study_dir=tmp_path, out_dir=None, clock=Clock())
    try:
        for i in range(1, 6):
            dev = f"exo{i}"
            msg = protocol.STATUS.encode(samples.status(device_id=dev))
            st.on_status(_Sample(keys.status(dev), _Payload(msg)))  # type: ignore[arg-type]
        assert sorted(st.tracks) == ["exo1", "exo2"]
        assert len(list(tmp_path.glob("*.journal"))) == 2
        again = protocol.STATUS.encode(samples.status(device_id="exo1", seq=2))
        st.on_status(_Sample(keys.status("exo1"), _Payload(again)))  # type: ignore[arg-type]
        last = st.tracks["exo1"].last_status
        assert last is not None
        assert last.seq == 2
        assert st.summary()["devices_refused"] == 3
    finally:
        st.close()
        session.close()


def test_flapping_publisher_tokens_keep_the_head_fetcher_bounded() -> None:
    """Every publisher token seen once kept a timer for good and sent two cache queries: 20 000
    tokens (a flapping or hostile peer) kept 20 000 timers. Now one fetch per data key per
    retry period, finished timers let go, at most HEAD_TIMERS pending."""
    session = open_session(ZenohConfig(listen=[endpoint(free_port())]))
    heads = CachedHeads(session, keys.telemetry("exo1"), lambda s: None, retry_s=0.05)
    gets: list[str] = []
    heads._fetch = gets.append  # type: ignore[method-assign]
    try:
        for i in range(2000):
            token = SimpleNamespace(
                kind=zenoh.SampleKind.PUT, key_expr=f"negdamp/exo1/telemetry/@adv/pub/x{i}"
            )
            heads._on_token(token)  # type: ignore[arg-type]
        assert gets == [keys.telemetry("exo1")]  # one data key: fetched once in the period
        for i in range(HEAD_TIMERS + 50):  # as many data keys: a timer each, up to the cap
            token = SimpleNamespace(
                kind=zenoh.SampleKind.PUT, key_expr=f"negdamp/d{i}/telemetry/@adv/pub/x"
            )
            heads._on_token(token)  # type: ignore[arg-type]
        assert len(heads._timers) <= HEAD_TIMERS
        wait_for("the retries fired", lambda: not any(t.is_alive() for t in heads._timers), 10.0)
        heads._on_token(  # type: ignore[arg-type]
            SimpleNamespace(kind=zenoh.SampleKind.PUT, key_expr="negdamp/z/telemetry/@adv/pub/x")
        )
        assert len(heads._timers) == 1  # the fired ones let go
    finally:
        heads.undeclare()
        session.close()


def test_a_flood_of_invented_keys_is_tallied_in_bounded_memory() -> None:
    """What the recorder quarantines (and every reader skips) is counted by key and reason; keys
    invented by a flood beyond MAX_TALLIED are counted together, none lost from the total."""
    tally = Skipped()
    n = MAX_TALLIED + 500
    for i in range(n):
        tally.add(f"negdamp/x{i}/telemetry", "schema")
    tally.add("negdamp/x0/telemetry", "schema")  # a key tallied already still counts as itself
    assert len(tally.counts) == MAX_TALLIED + 1
    assert tally.total == n + 1
    assert tally.counts[OTHER_KEYS, "schema"] == 500
    assert tally.counts["negdamp/x0/telemetry", "schema"] == 2


def test_a_study_that_cannot_be_opened_ends_the_station_with_its_reason(tmp_path: Path) -> None:
    """A corrupt journal used to fail every message of its device (each one trying to open it
    again) while the station tuned nothing and exited 0. Now the station ends at once, its error
    naming the device and the file (what `negdamp ground` prints, exit 2)."""
    journal = tmp_path / "negdamp-exo9-default.journal"
    journal.write_bytes(b'{"op_code": 0, "worker_id": "x"}\n\x00\xff garbage {{{\n')
    session = open_session(ZenohConfig(listen=[endpoint(free_port())]))
    st = Station(StationConfig(), session, study_dir=tmp_path, out_dir=None, clock=Clock())
    try:
        sample = _Sample(keys.telemetry("exo9"), _Payload(protocol.TELEMETRY.encode(batch(1))))
        with pytest.raises(NegdampError, match=r"study of device exo9 cannot be opened.*journal"):
            st._handle(st.on_telemetry, sample)
        assert st.errors == 0
    finally:
        st.close()
        session.close()


def test_tuner_settings_a_study_would_refuse_are_refused_when_read() -> None:
    """`config check` and `negdamp ground` once took them, and the station then failed on every
    device it met."""
    with pytest.raises(msgspec.ValidationError, match="beta_min"):
        msgspec.convert({"beta_min": 2.4, "beta_max": 1.5}, TunerConfig)
    with pytest.raises(msgspec.ValidationError, match="beta_min"):
        msgspec.convert({"beta_min": 0.0}, TunerConfig)
    with pytest.raises(msgspec.ValidationError, match="fixed_beta"):
        msgspec.convert({"strategy": "fixed", "beta_max": 2.0}, TunerConfig)  # fixed_beta 2.3
    # A fixed β outside the bounds matters only to the fixed strategy.
    assert msgspec.convert({"beta_max": 2.0}, TunerConfig).fixed_beta == 2.3


def test_a_device_s_configuration_is_asked_for_again_until_it_comes(station: Station) -> None:
    """A device flooded with queries answers only so many a second (device/link.py): a station
    whose first question went unanswered asks again every CONFIG_TIMEOUT_S (on its clock) until
    the configuration comes, then no more."""
    asked: list[int] = []
    answer = {"now": False}
    config = msgspec.json.encode({"device": {"controller": {"loop_hz": 500.0}}})

    def on_query(query: zenoh.Query) -> None:
        asked.append(1)
        if answer["now"]:
            query.reply(query.key_expr, config)

    queryable = station.session.declare_queryable(keys.config("exo9"), on_query)
    clock = station._clock
    assert isinstance(clock, Clock)
    try:
        key = keys.telemetry("exo9")
        for seq in range(1, 4):  # three batches at once: one question
            station._handle(
                station.on_telemetry, _Sample(key, _Payload(protocol.TELEMETRY.encode(batch(seq))))
            )
        wait_for("the first question", lambda: len(asked) == 1, 10.0)
        clock.t += CONFIG_TIMEOUT_S
        answer["now"] = True
        station._handle(
            station.on_telemetry, _Sample(key, _Payload(protocol.TELEMETRY.encode(batch(4))))
        )
        wait_for("the second question", lambda: len(asked) == 2, 10.0)
        second = station._asked["exo9"]
        wait_for("the answer", lambda: station.poll() >= 0 and "exo9" in station._answered, 10.0)
        clock.t += 2 * CONFIG_TIMEOUT_S
        station._handle(
            station.on_telemetry, _Sample(key, _Payload(protocol.TELEMETRY.encode(batch(5))))
        )
        assert station._asked["exo9"] == second  # not asked again (set before the query goes)
    finally:
        queryable.undeclare()
