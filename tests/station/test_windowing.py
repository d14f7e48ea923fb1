"""A collecting window takes a batch's samples at once (``Window.collect_batch``) exactly as it
would take them one by one (``Window.feed``), and the station's windows, scores and commands are
the same either way."""

from __future__ import annotations

import copy
import random
from pathlib import Path

import msgspec
import pytest

from device.controller import Flag
from ground_station.station.windowing import Feed, Window
from shared import protocol
from shared.config import TunerConfig
from shared.protocol import DeviceState
from tests.station.test_station import Walker, tuning_core, walk

FS = 500.0
ASSISTING = int(DeviceState.ASSISTING)


def collecting(rng: random.Random, cfg: TunerConfig) -> Window:
    w = Window(trial=1, beta=1.8, cmd_seq=7, published_at=0.0, resent_at=0.0, origin=0.0)
    w.phase = "collect"
    for i in range(rng.choice([0, 1, 500, round(cfg.window_s * FS) - rng.randint(1, 12)])):
        w.feed(cfg, FS, i / FS, 1.8, 7, ASSISTING, 0, 0.1, -0.1, 0.5, -0.5, 0, 0)
    return w


def perturbed(rng: random.Random, n: int) -> tuple[protocol.TelemetryBatch, list[int]]:
    """A batch of ``n`` samples for the window above, maybe with one sample that fails it."""
    beta, seq = [1.8] * n, [7] * n
    state, fault = [ASSISTING] * n, [0] * n
    at = rng.randrange(n)
    match rng.randrange(6):
        case 0:
            beta[at] = 1.8 + rng.choice([1e-6, -1e-6, 1e-10])  # 1e-10: within the tolerance
        case 1:
            seq[at] = 8
        case 2:
            state[at] = int(DeviceState.IDLE)
        case 3:
            fault[at] = 4
    q = [rng.uniform(-1, 1) for _ in range(n)]
    dq = [rng.uniform(-3, 3) for _ in range(n)]
    b = protocol.TelemetryBatch(
        seq=1, t_mono_s=5.0, device_id="exo9", tick0=0, t_s=[10.0 + i / FS for i in range(n)],
        q_left=q, q_right=[-x for x in q], dq_raw_left=dq, dq_raw_right=dq, dq_filt_left=dq,
        dq_filt_right=[-x for x in dq], stance=[0] * n, tau_cmd_left=[0.0] * n,
        tau_cmd_right=[0.0] * n, tau_applied_left=[0.0] * n, tau_applied_right=[0.0] * n,
        beta=beta, beta_cmd_seq=seq, flags=[rng.choice([0, int(Flag.SWAP)]) for _ in range(n)],
        fault=fault, state=state,
    )  # fmt: skip
    return b, [rng.randrange(3) for _ in range(n)]


def one(
    w: Window, cfg: TunerConfig, b: protocol.TelemetryBatch, i: int, terrain: list[int]
) -> Feed:
    return w.feed(
        cfg, FS, b.t_s[i], b.beta[i], b.beta_cmd_seq[i], b.state[i], b.fault[i], b.q_left[i],
        b.q_right[i], b.dq_filt_left[i], b.dq_filt_right[i], b.flags[i], terrain[i],
    )  # fmt: skip


def test_a_run_taken_at_once_is_the_run_taken_one_by_one() -> None:
    cfg = TunerConfig()
    rng = random.Random(3)
    took = refused = 0
    for _ in range(400):
        w = collecting(rng, cfg)
        n = rng.choice([1, 3, 10, 25])
        b, terrain = perturbed(rng, n)
        start = rng.randrange(n)
        ref = copy.deepcopy(w)
        k = w.collect_batch(cfg, FS, b, start, terrain)
        need = round(cfg.window_s * FS) - len(ref.t)
        feeds = [one(ref, cfg, b, i, terrain) for i in range(start, min(n, start + need))]
        if k:
            took += 1
            assert k == len(feeds)
            assert w == ref  # every field: angles, times, terrain, swaps, extending, phase
            assert feeds[:-1] == [Feed.NOTHING] * (k - 1)
            assert (feeds[-1] is Feed.FULL) == w.full(cfg, FS)
        else:
            refused += 1
            assert Feed.FAILED in feeds, feeds  # it refuses only what one by one would fail
    assert took > 50, took
    assert refused > 50, refused


@pytest.mark.parametrize("fault_at_s", [None, 7.014])
def test_the_station_scores_and_commands_the_same_either_way(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, fault_at_s: float | None
) -> None:
    """A 40 s walk through the station's core (a fault mid-batch in one case), with the
    batch path and with every sample fed one by one."""

    def run(folder: Path) -> tuple[list[object], list[object]]:
        core, out, clock = tuning_core(folder)
        dev = Walker(FS, batch=10)
        if fault_at_s is not None:
            real = dev.batch

            def batch(c: object) -> protocol.TelemetryBatch:
                b = real(c)  # type: ignore[arg-type]
                faults = [4 if abs(t - fault_at_s) < 0.5 / FS else 0 for t in b.t_s]
                return msgspec.structs.replace(b, fault=faults)

            dev.batch = batch  # type: ignore[method-assign]
        walk(core, out, dev, clock, 40.0)
        return [(c.beta, c.trial, c.seq, c.t_mono_s) for _, c in out.commands], [
            r for r, _ in out.windows
        ]

    fast = run(tmp_path / "fast")
    monkeypatch.setattr(Window, "collect_batch", lambda *a, **k: 0)
    slow = run(tmp_path / "slow")
    assert len(fast[1]) >= 12
    assert fast == slow
    if fault_at_s is not None:
        assert any(getattr(r, "reason", "") == "device not assisting" for r in fast[1])
