"""The β sweep's per-subject summary (issue #15 item 2): the quadratic's best β on the swept
range, interior or not, the curve's range against one window's SD; hand-computable curves."""

from __future__ import annotations

import itertools
import math

import pytest

from ground_station.cli import sim as sim_cli
from ground_station.offline import experiments
from ground_station.offline.experiments import SweepPoint, best_of_curve
from ground_station.offline.tune_eval import MIN_SEGMENT_S, random_course
from shared.config import DEFAULT_SUBJECT, CourseConfig, Segment, Terrain

BETAS = (1.0, 1.25, 1.5, 1.75, 2.0, 2.25, 2.5)


def _points(f, sd: float = 0.01, windows: int = 5) -> list[SweepPoint]:  # type: ignore[no-untyped-def]
    return [
        SweepPoint(
            subject="P1",
            terrain="level",
            beta=b,
            windows=windows,
            rom_rad_mean=0.5,
            jerk_mean=10.0,
            objective_mean=f(b),
            objective_sd=sd,
        )
        for b in BETAS
    ]


def test_concave_curve_has_its_vertex_as_best() -> None:
    best = best_of_curve(_points(lambda b: 0.6 - 0.1 * (b - 1.8) ** 2))
    assert best.best_beta == pytest.approx(1.8)
    assert best.interior
    assert best.f_range == pytest.approx(0.1 * (0.8**2 - 0.05**2))  # f(1.75) − f(1.0)
    assert best.window_sd == pytest.approx(0.01)
    assert best.resolved  # 0.064 ≥ 2 × 0.01
    assert best.coef[0] == pytest.approx(-0.1)


def test_vertex_outside_the_range_is_clipped_and_not_interior() -> None:
    best = best_of_curve(_points(lambda b: -0.1 * (b - 3.0) ** 2))
    assert best.best_beta == 2.5
    assert not best.interior


def test_near_a_bound_is_not_interior() -> None:
    assert not best_of_curve(_points(lambda b: -((b - 2.4) ** 2))).interior
    assert best_of_curve(_points(lambda b: -((b - 2.3) ** 2))).interior


def test_upward_fit_takes_the_better_bound() -> None:
    # f opens upward with its minimum at 1.9: the higher end is at β_min (1.0 is 0.9 away, 2.5
    # only 0.6), where a vertex formula would give the minimum.
    best = best_of_curve(_points(lambda b: (b - 1.9) ** 2))
    assert best.best_beta == 1.0
    assert not best.interior
    assert best_of_curve(_points(lambda b: 0.02 * b)).best_beta == 2.5  # a line


def test_window_sd_pools_the_betas_by_degrees_of_freedom() -> None:
    pts = _points(lambda b: 0.0, sd=0.01, windows=3)
    pts = [
        SweepPoint(
            subject=p.subject,
            terrain=p.terrain,
            beta=p.beta,
            windows=p.windows if i else 11,
            rom_rad_mean=0.5,
            jerk_mean=10.0,
            objective_mean=0.005 * i,
            objective_sd=0.03 if i == 0 else 0.01,
        )
        for i, p in enumerate(pts)
    ]
    dof = [10, 2, 2, 2, 2, 2, 2]
    var = [0.03**2] + [0.01**2] * 6
    expected = math.sqrt(sum(d * v for d, v in zip(dof, var, strict=True)) / sum(dof))
    best = best_of_curve(pts)
    assert best.window_sd == pytest.approx(expected)
    assert best.f_range == pytest.approx(0.03)
    assert not best.resolved  # 0.03 < 2 × 0.0215


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"betas": (1.0, 2.5, 2.5)}, "3 distinct β"),
        ({"duration_s": 3.0}, "fewer than 2 windows"),
        ({"settle_s": -1.0}, "settle_s"),
    ],
)
def test_sweep_refuses_what_cannot_give_a_curve(kwargs: dict, needle: str) -> None:  # type: ignore[type-arg]
    args = {"betas": BETAS, "duration_s": 4.0, "settle_s": 0.0, **kwargs}
    with pytest.raises(ValueError, match=needle):
        experiments.sweep([DEFAULT_SUBJECT], terrains=(Terrain.LEVEL,), jobs=1, **args)


def test_sweep_reports_each_subject_and_the_pool() -> None:
    a = DEFAULT_SUBJECT
    b = experiments.draw_subjects(1, 3)[0]
    res = experiments.sweep(
        [a, b], betas=(1.0, 1.75, 2.5), terrains=(Terrain.LEVEL,), duration_s=4.0, settle_s=2.0,
        jobs=1,
    )  # fmt: skip
    assert {p.subject for p in res.points} == {a.subject_id, b.subject_id}
    assert [(x.subject, x.terrain) for x in res.best] == [(a.subject_id, "level"), ("S1", "level")]
    assert all(p.windows == 2 for p in res.points)
    pooled = next(p for p in res.pooled if p.beta == 1.0)
    assert pooled.subject == experiments.POOLED
    assert pooled.windows == 4
    mine = [p.objective_mean for p in res.points if p.beta == 1.0]
    assert pooled.objective_mean == pytest.approx(sum(mine) / 2)
    assert res.best_beta["level"] == res.pooled_best[0].best_beta
    assert res.settle_s == 2.0
    assert len(res.warnings) == sum(not x.resolved for x in res.best)


def test_walked_terrains_follow_the_course_up_to_the_duration() -> None:
    from ground_station import demo  # noqa: PLC0415

    course = CourseConfig(
        name="c",
        segments=[
            Segment(terrain=Terrain.STANDING, duration_s=5.0),
            Segment(terrain=Terrain.STAIR_ASCENT, duration_s=5.0),
            Segment(terrain=Terrain.LEVEL, duration_s=5.0),
            Segment(terrain=Terrain.STAIR_ASCENT, duration_s=5.0),
            Segment(terrain=Terrain.TURN, duration_s=5.0),
        ],
    )
    assert demo.walked_terrains(course, 12.0) == [Terrain.STAIR_ASCENT, Terrain.LEVEL]
    assert demo.walked_terrains(course, 25.0) == [Terrain.STAIR_ASCENT, Terrain.LEVEL, Terrain.TURN]
    assert demo.walked_terrains(course, 5.0) == []


def test_status_reader_keeps_each_device_s_latest_line(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from ground_station import demo  # noqa: PLC0415

    log = tmp_path / "ground.log"
    log.write_text(
        "negdamp ground ground: tuning '*'\n"
        "exo1:  500.0 Hz  late 0.00%  β 1.75  f —  windows 0 scored/1 failed  gaps 0  drops 0\n"
        "exo1:  499.9 Hz  late 0.01%  β 2.10  f 0.5900  windows 3 scored/1 failed  gaps 0  drop"
    )
    r = demo.StatusReader(log)
    assert r.poll()
    assert r.line(12.0, 90.0) == "[ 12 s/90 s] exo1: 500.0 Hz, β 1.75, 0 windows (1 failed)"
    assert not r.poll()  # the half-written line waits for its end
    with log.open("a") as f:
        f.write("s 0\nexo2:     — Hz  late —  β —  f —  windows 0 scored/0 failed  gaps 0\n")
    assert r.poll()
    assert r.line(13.0, 90.0) == (
        "[ 13 s/90 s] exo1: 499.9 Hz, β 2.10, 3 windows (1 failed) | "
        "exo2: — Hz, β —, 0 windows (0 failed)"
    )


def test_the_paper_s_ordering_is_judged_only_with_its_three_terrains() -> None:
    """Best β highest on stairs up, lowest on stairs down (§III): None without one of them."""
    sa, lv, sd = (t.value for t in (Terrain.STAIR_ASCENT, Terrain.LEVEL, Terrain.STAIR_DESCENT))
    assert experiments._ordered_as_paper({sa: 2.0, lv: 1.5, sd: 1.1}) is True
    assert experiments._ordered_as_paper({sa: 1.0, lv: 1.5, sd: 1.1}) is False
    assert experiments._ordered_as_paper({lv: 1.5}) is None
    assert experiments._ordered_as_paper({sa: 2.0, lv: 1.5}) is None


@pytest.mark.parametrize("seconds", [10.0, 12.5, 29.0, 47.3, 300.0])
def test_a_random_course_is_as_long_as_asked(seconds: float) -> None:
    """tune-eval's courses end at their length (a short remainder lengthens the segment before
    it instead of overshooting), every segment 10 s at least, no terrain twice in a row."""
    for seed in range(20):
        segs = random_course(seed, seconds).segments
        assert sum(s.duration_s for s in segs) == pytest.approx(seconds, abs=1e-6)
        assert all(s.duration_s >= MIN_SEGMENT_S - 1e-9 for s in segs), segs
        assert all(a.terrain is not b.terrain for a, b in itertools.pairwise(segs))


def test_a_random_course_refuses_to_be_shorter_than_a_segment() -> None:
    with pytest.raises(ValueError, match="shorter than 10 s"):
        random_course(0, 9.9)
    assert sim_cli._MIN_COURSE_S == MIN_SEGMENT_S  # the CLI's own (kept there for a fast --help)
