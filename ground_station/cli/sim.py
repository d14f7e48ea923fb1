"""``negdamp sim``: the offline simulator (treadmill protocol, multi-terrain course, β sweep).

The simulator, its figures and NumPy are imported when a command runs, not for ``--help``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from shared import argtypes as types
from shared.config import ControllerConfig, SubjectConfig, Terrain, TunerConfig, load_toml
from shared.errors import NegdampError

if TYPE_CHECKING:
    from ground_station.offline import experiments, tune_eval

PAPER_BETA_TREADMILL = 2.3
"""The paper's fixed β on the treadmill (§II-C); ``experiments.PAPER_BETA_TREADMILL``."""
VARIANT_NAMES = (
    "paper",
    "warm",
    "forget",
    "context",
    "context-noprior",
    "context-model",
    "context-r2",
    "context-r3",
    "context-radius2",
    "context-radius3",
    "context-diff",
    "random",
    "fixed",
    "fixed-1.1",
)
"""``tune_eval.VARIANTS``' names (a test keeps them equal), here so ``--help`` imports no Optuna."""
WALKING = tuple(t.value for t in Terrain if t is not Terrain.STANDING)
SWEEP_TERRAINS = (Terrain.LEVEL.value, Terrain.STAIR_ASCENT.value, Terrain.STAIR_DESCENT.value)
MIN_TREADMILL_MINUTES = 3.5
"""``experiments.MIN_TREADMILL_WALK_S`` / 60: the last 2 min in metabolic steady state (§II-E)."""
_C = ControllerConfig()
BETA = types.number(ge=_C.beta_min, le=_C.beta_max, unit="N·m·s/rad", why="the device's β range")
_WINDOW_S = TunerConfig().window_s
_MIN_COURSE_S = 10.0
"""tune-eval's shortest course: one segment (ground_station.offline.tune_eval.MIN_SEGMENT_S)."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(
        dest="what", required=True, metavar="{treadmill,course,sweep,tune-eval}"
    )
    _treadmill_arguments(_command(sub, "treadmill", "the paper's treadmill protocol and Table I"))
    _course_arguments(_command(sub, "course", "the multi-terrain course (Figs. 7-8)"))
    _sweep_arguments(
        _command(sub, "sweep", "the tuner objective f(β) per subject and terrain, fixed β")
    )
    _tune_eval_arguments(
        _command(
            sub,
            "tune-eval",
            "tuner strategies over random terrain courses and simulated subjects (offline)",
        )
    )


def _command(sub: Any, name: str, help_text: str) -> argparse.ArgumentParser:
    """A subcommand with the options every one takes."""
    p: argparse.ArgumentParser = sub.add_parser(name, help=help_text)
    p.add_argument("--seed", type=types.seed, default=0, help="random seed (default 0)")
    p.add_argument("--out", help="output folder (default runs/<kind>-<timestamp>)")
    p.add_argument(
        "--json",
        type=types.output_file,
        metavar="PATH",
        help="also write the printed numbers as JSON",
    )
    return p


def _treadmill_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--subjects", type=types.integer(ge=1, le=100), default=5, help="subjects (default 5)"
    )
    p.add_argument("--beta", type=BETA, default=PAPER_BETA_TREADMILL, help="fixed β (2.3)")
    p.add_argument(
        "--minutes",
        type=types.number(
            ge=MIN_TREADMILL_MINUTES,
            le=120.0,
            unit="min",
            why="the metabolic cost is the last 2 min of walking, in steady state (§II-E)",
        ),
        default=5.0,
        help=f"walking time per trial (default 5, as the paper; at least {MIN_TREADMILL_MINUTES})",
    )
    p.add_argument("--jobs", type=types.jobs, default=2, help="parallel processes (default 2)")
    p.add_argument(
        "--calorimetry-out",
        metavar="DIR",
        help="also write each trial's simulated calorimetry (time, VO₂, VCO₂) as CSV here",
    )


def _course_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--beta", type=BETA, default=PAPER_BETA_TREADMILL, help="fixed β (2.3)")
    p.add_argument("--course", metavar="FILE.toml", help="course file (default: the 90 s route)")
    p.add_argument(
        "--subject", metavar="FILE.toml", help="subject file (default: S1 of the cohort)"
    )


def _sweep_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--betas", type=BETA, nargs="+", help="fixed β, three at least (default 1.0 1.25 … 2.5)"
    )
    p.add_argument(
        "--subjects", type=types.integer(ge=1, le=200), default=3, help="subjects (default 3)"
    )
    p.add_argument(
        "--subject-seed", type=types.seed, help="seed of the subject draw (default: --seed)"
    )
    p.add_argument(
        "--subject",
        metavar="FILE.toml",
        action="append",
        help="sweep this subject instead of a draw (repeat for several)",
    )
    p.add_argument(
        "--terrains",
        nargs="+",
        choices=WALKING,
        default=list(SWEEP_TERRAINS),
        help="walking terrains (default level, stair_ascent, stair_descent)",
    )
    p.add_argument(
        "--duration",
        type=types.number(
            ge=2 * _WINDOW_S, le=3600.0, unit="s", why=f"two {_WINDOW_S:g} s windows per point"
        ),
        default=40.0,
        help="scored seconds per subject, terrain and β (default 40)",
    )
    p.add_argument(
        "--settle",
        type=types.number(ge=0.0, le=1800.0, unit="s"),
        default=60.0,
        help="seconds walked at each β before scoring: the person learns the device's torque "
        "(default 60)",
    )
    p.add_argument(
        "--w-jerk",
        type=types.number(ge=0.0, le=1.0),
        help="objective jerk weight (default from config)",
    )
    p.add_argument("--jobs", type=types.jobs, default=2, help="parallel processes (default 2)")


def _tune_eval_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--variants",
        nargs="+",
        choices=VARIANT_NAMES,
        default=list(VARIANT_NAMES),
        help="strategies to compare (default: all)",
    )
    p.add_argument(
        "--subjects", type=types.integer(ge=1, le=200), default=5, help="subjects (default 5)"
    )
    p.add_argument("--subject-seed", type=types.seed, default=0, help="seed of the subject draw")
    p.add_argument(
        "--courses", type=types.integer(ge=1, le=200), default=3, help="random courses (3)"
    )
    p.add_argument("--course-seed", type=types.seed, default=0, help="seed of the first course")
    p.add_argument(
        "--course-minutes",
        type=types.number(
            ge=_MIN_COURSE_S / 60.0, le=600.0, unit="min", why="one segment of 10 s at least"
        ),
        default=5.0,
        help="length of each course (default 5)",
    )
    p.add_argument(
        "--reference-s",
        type=types.number(
            ge=2 * _WINDOW_S, le=3600.0, unit="s", why=f"two {_WINDOW_S:g} s windows per point"
        ),
        default=30.0,
        help="seconds per β and terrain of each subject's fixed-β reference sweep (default 30)",
    )
    p.add_argument("--jobs", type=types.jobs, default=2, help="parallel processes (default 2)")


def _write_results(out: Path, name: str, res: Any, json_path: str | None) -> Path:
    """``out/<name>.json`` and, if asked, ``--json``: the printed numbers; the first's path."""
    from ground_station.output import write_json  # noqa: PLC0415

    path = out / f"{name}.json"
    write_json(path, res)
    write_json(json_path, res)
    return path


def run(args: argparse.Namespace) -> int:
    if args.what == "tune-eval":
        return _tune_eval(args)
    if args.what == "treadmill":
        return _treadmill(args)
    if args.what == "course":
        return _course(args)
    return _sweep(args)


def _treadmill(args: argparse.Namespace) -> int:
    from ground_station.offline import experiments, figures  # noqa: PLC0415
    from ground_station.output import progress, run_dir  # noqa: PLC0415

    out = run_dir(args.out, "treadmill")
    subjects = experiments.draw_subjects(args.subjects, args.seed)
    cal_dir = Path(args.calorimetry_out) if args.calorimetry_out else None
    if cal_dir is not None:
        try:
            cal_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise NegdampError(f"cannot create {cal_dir}: {exc.strerror}") from None
    t0 = time.perf_counter()
    with progress(2 * len(subjects), "treadmill") as bar:
        res = experiments.treadmill(
            subjects,
            beta=args.beta,
            walk_s=60.0 * args.minutes,
            seed=args.seed,
            jobs=args.jobs,
            on_done=bar.update,
            calorimetry_dir=cal_dir,
        )
    elapsed = time.perf_counter() - t0
    walk_s = 60.0 * args.minutes
    rest = experiments.REST_WINDOW_S
    end = experiments.REST_S + walk_s
    print(
        f"Treadmill protocol: {len(res.subjects)} subjects, 1.1 m/s, {args.minutes:g} min no-exo "
        f"and {args.minutes:g} min with β = {res.beta:g}, the latter after "
        f"{experiments.FAMILIARIZATION_S / 60:g} min of walking with the device (§II-C; simulated; "
        f"{elapsed:.1f} s)\n"
        f"metabolic cost: mean of t = {end - experiments.METABOLIC_LAST_S:g}–{end:g} s (the last "
        f"{experiments.METABOLIC_LAST_S / 60:g} min of walking) minus the rest t = {rest[0]:g}–"
        f"{rest[1]:g} s of each trial (§II-E)\n"
    )
    _print_treadmill_tables(res)
    figs = figures.treadmill_figures(res, out)
    _write_results(out, "treadmill", res, args.json)
    print(f"figures: {', '.join(str(f) for f in figs)}")
    return 0


def _print_treadmill_tables(res: experiments.TreadmillResult) -> None:
    """Table I and the per-condition numbers, one column per subject."""
    from ground_station.output import table  # noqa: PLC0415

    subs = res.subjects
    print("Table I")
    print(
        table(
            ["metric", *(s.subject.subject_id for s in subs)],
            [
                ["(MC_exo - MC_noexo)/MC_noexo·100 (%)", *(s.mc_change_pct for s in subs)],
                ["Γ_exo,max / weight (N·m/kg)", *(s.peak_torque_nm_kg for s in subs)],
                ["Cadence_exo / Cadence_noexo", *(s.cadence_ratio for s in subs)],
            ],
        )
    )
    print()
    print(
        table(
            ["per condition", *(s.subject.subject_id for s in subs)],
            [
                ["height (m)", *(s.subject.height_m for s in subs)],
                ["mass (kg)", *(s.subject.mass_kg for s in subs)],
                ["negative power, exo (%)", *(s.negative_power_pct for s in subs)],
                ["stance/swing, no exo", *(s.noexo.bout.stance_swing_ratio for s in subs)],
                ["stance/swing, exo", *(s.exo.bout.stance_swing_ratio for s in subs)],
                ["cadence, no exo (steps/min)", *(s.noexo.bout.cadence_steps_min for s in subs)],
                ["hip ROM, no exo (°)", *(s.noexo.bout.rom_deg for s in subs)],
                ["hip ROM, exo (°)", *(s.exo.bout.rom_deg for s in subs)],
                ["net metabolic, no exo (W)", *(s.noexo.metabolic_net_w for s in subs)],
                ["net metabolic, exo (W)", *(s.exo.metabolic_net_w for s in subs)],
            ],
        )
    )
    sd = (
        " (one subject: no SD)"
        if res.sd_mc_change_pct is None
        else f" ± {res.sd_mc_change_pct:.1f}"
    )
    print(f"\nMC change {res.mean_mc_change_pct:.1f}{sd} % (paper: −7.2 ± 2.6 %)")


def _course(args: argparse.Namespace) -> int:
    from ground_station.output import progress, run_dir, table  # noqa: PLC0415
    from shared.config import CourseConfig, default_course  # noqa: PLC0415

    # The files and the output folder first: a bad one is named at once, before the simulator,
    # SciPy and Matplotlib load (~2.5 s on the 2-vCPU lab machine).
    course: CourseConfig = load_toml(args.course, CourseConfig) if args.course else default_course()
    given = load_toml(args.subject, SubjectConfig) if args.subject else None
    out = run_dir(args.out, "course")
    from device.sim.runner import simulate  # noqa: PLC0415
    from ground_station.offline import experiments, figures  # noqa: PLC0415

    subject = given or experiments.draw_subjects(1, args.seed)[0]
    n = round(course.duration_s)
    controller = ControllerConfig()
    t0 = time.perf_counter()
    with progress(n, "course") as bar:
        bar.unit = "s"
        log = simulate(
            subject,
            course,
            beta=args.beta,
            seed=args.seed,
            controller=controller,
            progress=lambda k: bar.update(round(k / controller.loop_hz) - bar.n),
        )
    elapsed = time.perf_counter() - t0
    res = experiments.course_metrics(log, course.name, args.beta)
    print(
        f"Course {course.name!r}: {course.duration_s:g} s, subject {subject.subject_id} "
        f"({subject.height_m} m, {subject.mass_kg} kg), β = {args.beta:g}; simulated in "
        f"{elapsed:.2f} s ({course.duration_s / elapsed:.0f}× real time)\n"
    )
    print(
        table(
            ["terrain", "time (s)", "negative power (%)", "peak |Γ| (N·m)", "mean β"],
            [
                [
                    f"{t.tag} {t.terrain}",
                    t.seconds,
                    t.negative_power_pct,
                    t.peak_torque_nm,
                    t.beta_mean,
                ]
                for t in res.terrains
            ],
        )
    )
    figs = figures.course_figures(log, res, out)
    _write_results(out, "course", res, args.json)
    print(f"\nfigures: {', '.join(str(f) for f in figs)}")
    return 0


def _sweep_subjects(args: argparse.Namespace) -> list[SubjectConfig]:
    """The ``--subject`` files, else ``--subjects`` drawn with ``--subject-seed``."""
    if args.subject:
        subjects = [load_toml(f, SubjectConfig) for f in args.subject]  # a bad file: named now
        from ground_station.offline import experiments  # noqa: PLC0415

        ids = [s.subject_id for s in subjects]
        if len(set(ids)) != len(ids) or experiments.POOLED in ids:
            raise NegdampError(
                f"--subject: the files' subject_id must be distinct and not "
                f"{experiments.POOLED!r}, got {ids}"
            )
        return subjects
    from ground_station.offline import experiments  # noqa: PLC0415

    seed = args.seed if args.subject_seed is None else args.subject_seed
    return experiments.draw_subjects(args.subjects, seed)


def _sweep(args: argparse.Namespace) -> int:
    import msgspec  # noqa: PLC0415

    subjects = _sweep_subjects(args)  # a bad --subject file is named before the simulator loads
    from ground_station.offline import experiments, figures  # noqa: PLC0415
    from ground_station.output import progress, run_dir  # noqa: PLC0415

    betas = sorted(set(args.betas or experiments.DEFAULT_SWEEP_BETAS))
    if len(betas) < experiments.MIN_SWEEP_BETAS:
        raise NegdampError(
            f"--betas: a quadratic fit needs {experiments.MIN_SWEEP_BETAS} distinct β, got "
            f"{' '.join(f'{b:g}' for b in betas)}"
        )
    tuner = TunerConfig()
    if args.w_jerk is not None:
        tuner = msgspec.structs.replace(tuner, w_jerk_s3_per_rad=args.w_jerk)
    terrains = [Terrain(t) for t in dict.fromkeys(args.terrains)]
    out = run_dir(args.out, "sweep")
    t0 = time.perf_counter()
    with progress(len(terrains) * len(betas) * len(subjects), "sweep") as bar:
        res = experiments.sweep(
            subjects,
            betas=betas,
            terrains=terrains,
            duration_s=args.duration,
            settle_s=args.settle,
            tuner=tuner,
            seed=args.seed,
            jobs=args.jobs,
            on_done=bar.update,
        )
    print(
        f"β sweep: {len(subjects)} subjects × {len(terrains)} terrains × {len(betas)} β; per "
        f"point {args.settle:g} s walked, then {args.duration:g} s scored in {res.window_s:g} s "
        f"windows ({time.perf_counter() - t0:.0f} s)\nf = {res.w_rom_per_rad:g}·ROM(rad) − "
        f"{res.w_jerk_s3_per_rad:g}·mean|jerk|(rad/s³); cells: mean ± SD of one window"
    )
    _print_sweep(res, terrains)
    figs = [figures.sweep_figure(res, out), figures.sweep_subjects_figure(res, out)]
    _write_results(out, "sweep", res, args.json)
    print(f"figures: {', '.join(str(f) for f in figs)}")
    return 0


def _print_sweep(res: experiments.SweepResult, terrains: list[Terrain]) -> None:
    """One table per subject, the pooled one, and what the bests say across subjects."""
    import statistics  # noqa: PLC0415

    from ground_station.offline import experiments  # noqa: PLC0415

    for sid in [*res.subjects, experiments.POOLED]:
        pts = res.points if sid != experiments.POOLED else res.pooled
        bests = res.best if sid != experiments.POOLED else res.pooled_best
        title = "pooled (every subject's windows)" if sid == experiments.POOLED else sid
        print(f"\n{title}")
        print(_sweep_table(res.betas, [p for p in pts if p.subject == sid], bests, sid, terrains))
    print()
    for terr in terrains:
        bs = [b for b in res.best if b.terrain == terr.value]
        spread = statistics.stdev(b.best_beta for b in bs) if len(bs) > 1 else None
        print(
            f"{terr.value}: best β interior for {sum(b.interior for b in bs)}/{len(bs)} subjects; "
            f"SD across subjects "
            f"{'— (one subject)' if spread is None else f'{spread:.2f} N·m·s/rad'}; "
            f"f range ≥ 2 × window SD for {sum(b.resolved for b in bs)}/{len(bs)}"
        )
    w = res.balanced_w_jerk_s3_per_rad
    print(
        "weight that balances the two terms' spread: w_jerk = "
        f"{'— (jerk does not vary with β)' if w is None else f'{w:.4g}'}"
    )
    verdict = {True: "yes", False: "no", None: "— (needs stair ascent, level and stair descent)"}[
        res.ordering_as_paper
    ]
    print(f"pooled best β ordered as in the paper (ascent > level > descent): {verdict}")
    for warning in res.warnings:
        print(f"warning: {warning}")


def _sweep_table(
    betas: list[float],
    pts: list[experiments.SweepPoint],
    bests: list[experiments.SweepBest],
    subject: str,
    terrains: list[Terrain],
) -> str:
    from ground_station.output import table  # noqa: PLC0415

    rows = []
    for terr in terrains:
        b = next(x for x in bests if x.subject == subject and x.terrain == terr.value)
        cells = [p for p in pts if p.terrain == terr.value]
        rows.append(
            [
                terr.value,
                *(f"{p.objective_mean:.4f}±{p.objective_sd:.4f}" for p in cells),
                b.best_beta,
                "yes" if b.interior else "no",
                f"{b.f_range:.4f}",
                f"{b.window_sd:.4f}",
            ]
        )
    head = ["terrain", *(f"β={x:g}" for x in betas), "best β", "interior", "f range", "window SD"]
    return table(head, rows)


def _tune_eval(args: argparse.Namespace) -> int:
    from ground_station.offline import figures, tune_eval  # noqa: PLC0415
    from ground_station.output import progress, run_dir  # noqa: PLC0415

    variants = [tune_eval.VARIANTS[v] for v in dict.fromkeys(args.variants)]
    out = run_dir(args.out, "tune-eval")
    course_s = 60.0 * args.course_minutes
    total = args.subjects + args.subjects * args.courses * len(variants)
    t0 = time.perf_counter()
    with progress(total, "tune-eval") as bar:
        res = tune_eval.evaluate(
            variants,
            n_subjects=args.subjects,
            subject_seed=args.subject_seed,
            n_courses=args.courses,
            course_seed=args.course_seed,
            course_s=course_s,
            tuner_seed=args.seed,
            reference_s=args.reference_s,
            jobs=args.jobs,
            on_done=bar.update,
        )
    print(
        f"tuner evaluation: {args.subjects} subjects (seed {args.subject_seed}) × "
        f"{args.courses} courses of {args.course_minutes:g} min (seeds {args.course_seed}–"
        f"{args.course_seed + args.courses - 1}), tuner seed {args.seed}; "
        f"{time.perf_counter() - t0:.0f} s\n"
    )
    _print_tune_eval_table(res)
    fig = figures.tune_eval_figure(res, out)
    runs = _write_results(out, "tune_eval", res, args.json)
    print(f"\nfigure: {fig}   all runs: {runs}")
    return 0


def _paired_text(d: tuple[float, float] | None) -> str:
    """A paired regret difference as "mean ± se" ×10³ (— when there is none)."""
    return "—" if d is None else f"{d[0] * 1e3:+.2f} ± {d[1] * 1e3:.2f}"


def _print_tune_eval_table(res: tune_eval.EvalResult) -> None:
    """One row per strategy: regret, time to adapt, oscillation, failures, step time."""
    from ground_station.output import table  # noqa: PLC0415

    print(
        table(
            [
                "variant",
                "regret ×1e3",
                "± se",
                "runs better than paper",
                "adapt (s)",
                "adapt p50 (s)",
                "never adapted (%)",
                "|Δβ| per window",
                "|Δβ| in bout",
                "− paper ×1e3",
                "− fixed ×1e3",
                "failed",
                "step ms p50",
                "step ms max",
            ],
            [
                [
                    s.variant,
                    s.regret_mean * 1e3,
                    s.regret_se * 1e3,
                    "—" if s.regret_vs_paper_wins is None else f"{s.regret_vs_paper_wins}/{s.runs}",
                    s.adapt_s_mean,
                    s.adapt_s_median,
                    s.adapt_censored_pct,
                    s.oscillation_mean,
                    s.oscillation_in_bout_mean,
                    _paired_text(s.regret_minus_paper),
                    _paired_text(s.regret_minus_fixed),
                    f"{s.failed}/{s.windows}",
                    s.step_ms_median,
                    s.step_ms_max,
                ]
                for s in res.summaries
            ],
        )
    )
