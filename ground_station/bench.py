"""``negdamp bench``: the project's benchmarks, each beside a baseline measured in the same run.

These machines are noisy (2 vCPUs with steal): every figure is a median over repetitions, printed
next to a baseline run side by side, with the machine it ran on. Results and the commands that
produced them are kept in docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import statistics
import time
from collections.abc import Callable

import msgspec
import numpy as np
from scipy import signal

from device.controller import Measurement, Mode, Params, State, step
from device.sim.runner import simulate
from ground_station import offline
from ground_station.output import table, write_json
from shared.config import ControllerConfig, default_course
from shared.errors import NegdampError


class BenchResult(msgspec.Struct, frozen=True, kw_only=True):
    name: str
    value: float
    unit: str
    baseline: str
    baseline_value: float | None
    ratio: float | None
    """baseline / value for times (how many times faster than the baseline)."""
    target: str
    ok: bool | None
    repeats: int


class BenchReport(msgspec.Struct, frozen=True, kw_only=True):
    machine: dict[str, str]
    results: list[BenchResult]


def machine() -> dict[str, str]:
    cpu = "unknown"
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return {
        "cpu": cpu,
        "cores": str(os.cpu_count()),
        "python": platform.python_version(),
        "platform": platform.platform(),
    }


def _median_time(fn: Callable[[], object], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _measurements(n: int) -> list[Measurement]:
    rng = np.random.default_rng(0)
    t = np.arange(n) / 500.0
    q = 0.35 * np.sin(2 * np.pi * 0.87 * t)[:, None] + np.array([0.17, 0.17])
    q[:, 1] = 0.17 + 0.35 * np.sin(2 * np.pi * 0.87 * t + np.pi)
    dq = np.gradient(q, t, axis=0) + 0.01 * rng.standard_normal(q.shape)
    return [
        Measurement(float(q[i, 0]), float(q[i, 1]), float(dq[i, 0]), float(dq[i, 1]))
        for i in range(n)
    ]


def naive_step_factory() -> Callable[[Measurement, float], tuple[float, float]]:
    """The obvious implementation of the same law: numpy arrays, ``lfilter`` per sample."""
    b, a = signal.butter(2, 4.0, fs=500.0)
    zi = [np.zeros(2), np.zeros(2)]
    r = np.array([[1.0, -1.0], [0.0, 1.0]])
    stance = [0]

    def naive(m: Measurement, beta: float) -> tuple[float, float]:
        v = np.empty(2)
        for leg, x in enumerate((m.dq_left, m.dq_right)):
            y, zi[leg] = signal.lfilter(b, a, [x], zi=zi[leg])
            v[leg] = y[0]
        if v[0] < 0 < v[1]:
            stance[0] = 0
        elif v[1] < 0 < v[0]:
            stance[0] = 1
        order = [0, 1] if stance[0] == 0 else [1, 0]
        gam = beta * r @ v[order]
        tau = np.empty(2)
        tau[order] = np.clip(gam, -20.0, 20.0)
        return float(tau[0]), float(tau[1])

    return naive


def bench_controller(repeats: int) -> BenchResult:
    """Controller step per tick: median over batches of 1000 ticks."""
    ms = _measurements(1000)
    p = Params.from_config(ControllerConfig())
    assist = int(Mode.ASSIST)

    def batch() -> None:
        s = State()
        for m in ms:
            s, _ = step(p, s, m, 2.3, 0.002, assist)

    naive = naive_step_factory()

    def naive_batch() -> None:
        for m in ms[:200]:
            naive(m, 2.3)

    per_tick = _median_time(batch, max(repeats * 10, 20)) / len(ms)
    naive_tick = _median_time(naive_batch, max(repeats, 5)) / 200
    us, naive_us = per_tick * 1e6, naive_tick * 1e6
    return BenchResult(
        name="controller step (per tick)",
        value=us,
        unit="µs",
        baseline="numpy + lfilter per sample",
        baseline_value=naive_us,
        ratio=naive_us / us,
        target="≤ 5 µs median",
        ok=us <= 5.0,
        repeats=max(repeats * 10, 20),
    )


def bench_course(repeats: int) -> list[BenchResult]:
    """The 90 s course unpaced (warm: numba cache loaded), and the interpreted plant beside it."""
    course = default_course()
    subject = offline.draw_subjects(1, 0)[0]
    t0 = time.perf_counter()
    simulate(subject, course, beta=2.3)
    cold = time.perf_counter() - t0
    warm = _median_time(lambda: simulate(subject, course, beta=2.3), repeats)
    interp = _median_time(lambda: simulate(subject, course, beta=2.3, jit=False), 1)
    return [
        BenchResult(
            name="90 s course, unpaced",
            value=warm,
            unit="s",
            baseline="same loop, plant interpreted (no numba)",
            baseline_value=interp,
            ratio=interp / warm,
            target=f"≤ 0.3 s (≥ 300× real time); now {course.duration_s / warm:.0f}×",
            ok=warm <= 0.3,
            repeats=repeats,
        ),
        BenchResult(
            name="90 s course, first run in a process",
            value=cold,
            unit="s",
            baseline="",
            baseline_value=None,
            ratio=None,
            target="(includes loading the compiled plant)",
            ok=None,
            repeats=1,
        ),
    ]


def bench_treadmill(repeats: int) -> BenchResult:
    """The whole treadmill protocol: 5 subjects × 2 conditions × 5 min (+ 2 min rest each)."""
    subjects = offline.draw_subjects(5, 0)
    par = _median_time(lambda: offline.treadmill(subjects, jobs=2), max(1, repeats // 3))
    serial = _median_time(lambda: offline.treadmill(subjects, jobs=1), 1)
    return BenchResult(
        name="treadmill protocol 5×2×5 min",
        value=par,
        unit="s",
        baseline="same, one process",
        baseline_value=serial,
        ratio=serial / par,
        target="≤ 20 s",
        ok=par <= 20.0,
        repeats=max(1, repeats // 3),
    )


BENCHMARKS: dict[str, Callable[[int], BenchResult | list[BenchResult]]] = {
    "controller": bench_controller,
    "course": bench_course,
    "treadmill": bench_treadmill,
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--only", nargs="+", choices=list(BENCHMARKS), help="run only these")
    parser.add_argument("--repeats", type=int, default=5, help="repetitions (median; default 5)")
    parser.add_argument("--json", metavar="PATH", help="also write the results as JSON")


def run(args: argparse.Namespace) -> int:
    if args.repeats < 1:
        raise NegdampError(f"--repeats must be at least 1, got {args.repeats}")
    results: list[BenchResult] = []
    for name in args.only or list(BENCHMARKS):
        r = BENCHMARKS[name](args.repeats)
        results.extend(r if isinstance(r, list) else [r])
    info = machine()
    print(f"machine: {info['cpu']}, {info['cores']} cores, Python {info['python']}\n")

    def num(v: float | None) -> str:
        if v is None or not math.isfinite(v):
            return "—"
        return f"{v:.3g}"

    print(
        table(
            ["benchmark", "median", "unit", "baseline", "baseline", "×", "target", "ok"],
            [
                [
                    r.name,
                    num(r.value),
                    r.unit,
                    r.baseline or "—",
                    num(r.baseline_value),
                    num(r.ratio),
                    r.target,
                    {True: "yes", False: "NO", None: "—"}[r.ok],
                ]
                for r in results
            ],
        )
    )
    write_json(args.json, BenchReport(machine=info, results=results))
    return 0
