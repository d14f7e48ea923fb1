"""The offline experiments' figures: the treadmill protocol (paper Figs. 3–6), a course (Figs.
7–8), the β sweep and the tuner evaluation, written as PNG."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np

from device.sim.runner import RunLog
from ground_station.offline.experiments import CourseResult, SweepResult, TreadmillResult
from ground_station.report.plots import (
    GAIT,
    TERRAIN_COLORS,
    negative_power_figure,
    save_figure,
    timeline_figure,
)
from shared.config import TERRAIN_TAGS, Terrain

if TYPE_CHECKING:
    from ground_station.offline.tune_eval import EvalResult


def treadmill_figures(res: TreadmillResult, out: Path) -> list[Path]:
    """Figs. 3–6 of the paper from the simulated treadmill protocol."""
    out.mkdir(parents=True, exist_ok=True)
    subs = res.subjects
    names = [s.subject.subject_id for s in subs]
    paths = []

    fig, axes = plt.subplots(1, len(subs), figsize=(3.0 * len(subs), 3.0), sharey=True)
    for ax, s in zip(np.atleast_1d(axes), subs, strict=True):
        m = np.asarray(s.exo.bout.torque_profile_nm)
        sd = np.asarray(s.exo.bout.torque_profile_sd_nm)
        ax.fill_between(GAIT, m - sd, m + sd, alpha=0.25)
        ax.plot(GAIT, m)
        ax.axhline(0.0, color="k", lw=0.5)
        ax.set_title(f"{s.subject.subject_id} ({s.subject.mass_kg:.0f} kg)")
        ax.set_xlabel("gait cycle (%)")
    np.atleast_1d(axes)[0].set_ylabel("hip torque (N·m)")
    fig.suptitle(f"Fig. 3 — exoskeleton hip torque, β = {res.beta}")
    paths.append(save_figure(fig, out / "fig3_torque_profiles.png"))

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.5), gridspec_kw={"width_ratios": [2, 1]})
    for s in subs:
        a1.plot(GAIT, s.exo.bout.power_profile_w_kg or [], label=s.subject.subject_id)
    a1.axhline(0.0, color="k", lw=0.5)
    a1.set_xlabel("gait cycle (%)")
    a1.set_ylabel("power (W/kg)")
    a1.set_title("(A) P = ω·Γ, per subject")
    a1.legend(fontsize=8)
    a2.bar(names, [s.negative_power_pct for s in subs], color="#c44e52")
    a2.set_ylabel("negative power area (%)")
    a2.set_title("(B) negative / total power area")
    fig.suptitle("Fig. 4 — power transmission")
    paths.append(save_figure(fig, out / "fig4_power.png"))

    fig, ax = plt.subplots(figsize=(6, 3.5))
    x = np.arange(len(subs))
    ax.bar(x - 0.2, [s.noexo.bout.stance_swing_ratio for s in subs], 0.4, label="no exo")
    ax.bar(x + 0.2, [s.exo.bout.stance_swing_ratio for s in subs], 0.4, label="exo")
    ax.set_xticks(x, names)
    ax.set_ylabel("stance / swing time")
    ax.legend()
    ax.set_title("Fig. 5 — stance-to-swing ratio")
    paths.append(save_figure(fig, out / "fig5_stance_swing.png"))

    fig, axes = plt.subplots(1, len(subs), figsize=(3.0 * len(subs), 3.0), sharey=True)
    for ax, s in zip(np.atleast_1d(axes), subs, strict=True):
        ax.plot(GAIT, s.noexo.bout.angle_profile_deg, label="no exo")
        ax.plot(GAIT, s.exo.bout.angle_profile_deg, label="exo", ls="--")
        ax.set_title(s.subject.subject_id)
        ax.set_xlabel("gait cycle (%)")
    np.atleast_1d(axes)[0].set_ylabel("hip flexion (°)")
    np.atleast_1d(axes)[0].legend(fontsize=8)
    fig.suptitle("Fig. 6 — hip flexion/extension, no exo vs exo")
    paths.append(save_figure(fig, out / "fig6_hip_angle.png"))
    return paths


def course_figures(log: RunLog, res: CourseResult, out: Path) -> list[Path]:
    """Figs. 7–8: hip angle and torque over the course with terrain tags; negative power %."""
    out.mkdir(parents=True, exist_ok=True)
    ts = res.terrains
    return [
        timeline_figure(
            log.t_s,
            log.q,
            log.tau_applied,
            log.beta,
            log.truth.terrain,
            f"Fig. 7 — course {res.course!r}, subject {res.subject.subject_id}",
            out / "fig7_course.png",
        ),
        negative_power_figure(
            [s.tag for s in ts],
            [s.negative_power_pct for s in ts],
            [Terrain(s.terrain) for s in ts],
            out / "fig8_negative_power.png",
        ),
    ]


def sweep_figure(res: SweepResult, out: Path) -> Path:
    """The pooled objective (mean ± one window's SD, all subjects) vs β, per terrain, with ROM
    and jerk."""
    out.mkdir(parents=True, exist_ok=True)
    fig, (a1, a2, a3) = plt.subplots(1, 3, figsize=(13, 3.8))
    for terr in dict.fromkeys(p.terrain for p in res.pooled):
        pts = [p for p in res.pooled if p.terrain == terr]
        b = np.array([p.beta for p in pts])
        f = np.array([p.objective_mean for p in pts])
        sd = np.array([p.objective_sd for p in pts])
        color = TERRAIN_COLORS[Terrain(terr)]
        tag = TERRAIN_TAGS[Terrain(terr)]
        a1.errorbar(b, f - f.mean(), yerr=sd, color=color, capsize=3, label=tag)
        a1.plot(res.best_beta[terr], (f - f.mean()).max(), "*", color=color, ms=12)
        a2.plot(
            b,
            np.degrees([p.rom_rad_mean for p in pts]) - np.degrees(pts[0].rom_rad_mean),
            "o-",
            color=color,
            label=tag,
        )
        a3.plot(b, [p.jerk_mean - pts[0].jerk_mean for p in pts], "o-", color=color, label=tag)
    a1.set_xlabel("β (N·m·s/rad)")
    a1.set_ylabel("objective f − mean (★ best)")
    a1.legend()
    a1.set_title(f"f = {res.w_rom_per_rad:g}·ROM − {res.w_jerk_s3_per_rad:g}·jerk")
    a2.set_xlabel("β")
    a2.set_ylabel("ΔROM vs β = min (°)")
    a3.set_xlabel("β")
    a3.set_ylabel("Δ mean |jerk| (rad/s³)")
    fig.suptitle("Tuner objective over 2 s windows, fixed β, all subjects pooled")
    return save_figure(fig, out / "sweep_objective.png")


def sweep_subjects_figure(res: SweepResult, out: Path) -> Path:
    """Small multiples: one panel per subject, f(β) − its mean per terrain (error bars: one
    window's SD), the fitted quadratic dashed, and its best β marked (filled: interior)."""
    out.mkdir(parents=True, exist_ok=True)
    n = len(res.subjects)
    cols = min(n, 4)
    rows = -(-n // cols)
    fig, axes = plt.subplots(
        rows, cols, figsize=(3.4 * cols, 2.8 * rows), sharex=True, sharey=True, squeeze=False
    )
    grid = np.linspace(min(res.betas), max(res.betas), 100)
    for ax, sid in zip(axes.flat, res.subjects, strict=False):
        for best in (b for b in res.best if b.subject == sid):
            pts = [p for p in res.points if p.subject == sid and p.terrain == best.terrain]
            f = np.array([p.objective_mean for p in pts])
            terr = Terrain(best.terrain)
            color = TERRAIN_COLORS[terr]
            sd = [p.objective_sd for p in pts]
            ax.errorbar([p.beta for p in pts], f - f.mean(), yerr=sd, fmt="o", color=color,
                        ms=3, capsize=2, label=TERRAIN_TAGS[terr])  # fmt: skip
            ax.plot(grid, np.polyval(best.coef, grid) - f.mean(), "--", color=color, lw=1)
            y = float(np.polyval(best.coef, best.best_beta) - f.mean())
            ax.plot(best.best_beta, y, "*", ms=11, color=color,
                    markerfacecolor=color if best.interior else "white")  # fmt: skip
        ax.set_title(sid, fontsize=9)
        ax.axhline(0.0, color="k", lw=0.3)
    for ax in axes.flat[n:]:
        ax.set_visible(False)
    for ax in axes[-1]:
        ax.set_xlabel("β (N·m·s/rad)")
    for ax in axes[:, 0]:
        ax.set_ylabel("f − mean")
    axes.flat[0].legend(fontsize=7)
    fig.suptitle(
        f"f(β) per subject, {res.duration_s:g} s scored after {res.settle_s:g} s per β\n"
        "dashed: quadratic fit; ★ its best β (hollow: within 0.15 of a bound)",
        fontsize=10,
    )
    return save_figure(fig, out / "sweep_subjects.png")


def tune_eval_figure(res: EvalResult, out: Path) -> Path:
    """Regret, time to adapt and oscillation per variant; β over time on one course, paper
    beside the variant with the lowest regret, against each terrain's best β."""
    out.mkdir(parents=True, exist_ok=True)
    fig = plt.figure(figsize=(13, 7.5))
    grid = fig.add_gridspec(2, 3)
    names = [s.variant for s in res.summaries]
    x = np.arange(len(names))
    colors = ["tab:gray" if n == "paper" else "tab:blue" for n in names]
    a1, a2, a3 = (fig.add_subplot(grid[0, i]) for i in range(3))
    a1.bar(x, [s.regret_mean * 1e3 for s in res.summaries], color=colors,
           yerr=[s.regret_se * 1e3 for s in res.summaries], capsize=3)  # fmt: skip
    a1.set_ylabel("mean regret ×10³ (objective units)")
    a2.bar(x, [s.adapt_s_mean for s in res.summaries], color=colors)
    a2.set_ylabel("time to adapt after a terrain change (s)")
    a3.bar(x, [s.oscillation_mean for s in res.summaries], color=colors)
    a3.set_ylabel("mean |Δβ| per window (N·m·s/rad)")
    for a in (a1, a2, a3):
        a.set_xticks(x, names, rotation=30)
    a1.set_title("lower is better")
    trace = fig.add_subplot(grid[1, :])
    run0 = res.runs[0]
    key = (run0.subject_id, run0.course, run0.seed)
    tuned = [s for s in res.summaries if s.variant != "paper" and not s.variant.startswith("fixed")]
    best = min(tuned, key=lambda s: s.regret_mean).variant if tuned else None
    course = next(c for c in res.courses if c.name == run0.course)
    ref = next(r for r in res.references if r.subject_id == run0.subject_id)
    t0 = 0.0
    for seg in course.segments:
        b = ref.curves[seg.terrain.value].best_beta
        trace.axvspan(t0, t0 + seg.duration_s, color=TERRAIN_COLORS[seg.terrain], alpha=0.12)
        trace.hlines(b, t0, t0 + seg.duration_s, color="k", lw=2)
        trace.text(t0 + 1, 2.55, TERRAIN_TAGS[seg.terrain], fontsize=8)
        t0 += seg.duration_s
    for name, style in (("paper", "tab:gray"), (best, "tab:blue")):
        r = next(
            (r for r in res.runs if r.variant == name and (r.subject_id, r.course, r.seed) == key),
            None,
        )
        if r is not None:
            trace.step([w.t_start_s for w in r.windows], [w.beta for w in r.windows],
                       where="post", color=style, label=name)  # fmt: skip
    trace.set_ylim(0.9, 2.65)
    trace.set_xlabel(f"time (s) — subject {run0.subject_id}, course {run0.course}")
    trace.set_ylabel("β per window")
    trace.legend(loc="lower right", title="black: best fixed β of the terrain")
    fig.suptitle("Tuner strategies on simulated subjects and random terrain courses")
    return save_figure(fig, out / "tune_eval.png")
