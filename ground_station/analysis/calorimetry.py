"""Indirect calorimetry files: the metabolic cost change of a session against a no-exo one
(paper §II-E: Weir equation, last 2 min of each trial minus the resting rate, Table I).

A file is CSV with a header row and three columns — time (s), VO₂ (L/min), VCO₂ (L/min) — in
that order or named ``time_s``/``t``, ``vo2``/``vo2_l_min``, ``vco2``/``vco2_l_min`` (any case).
That is what a metabolic cart's fixed-interval or breath-by-breath export reduces to;
``negdamp sim treadmill --calorimetry-out DIR`` writes such files from the simulator.
"""

from __future__ import annotations

import csv
from pathlib import Path

import msgspec
import numpy as np

from ground_station.analysis import metrics
from shared.errors import NegdampError

_NAMES = {
    "t": ("time_s", "t", "time", "t_s"),
    "vo2": ("vo2_l_min", "vo2"),
    "vco2": ("vco2_l_min", "vco2"),
}


class Trial(msgspec.Struct, frozen=True, kw_only=True):
    path: str
    samples: int
    seconds: float
    net_w: float
    """Mean Weir rate over the last ``last_s`` minus the resting rate."""
    net_w_kg: float


class MetabolicChange(msgspec.Struct, frozen=True, kw_only=True):
    exo: Trial
    noexo: Trial
    rest_s: tuple[float, float]
    last_s: float
    change_pct: float
    """(MC_exo − MC_noexo) / MC_noexo · 100 (negative: the device saved energy)."""


def read(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t, VO₂, VCO₂) from a CSV; errors name the file, the line and the column."""
    try:
        text = path.read_text(encoding="utf-8-sig")
    except OSError as exc:
        raise NegdampError(f"{path}: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise NegdampError(f"{path}: not a text (CSV) file") from None
    rows = list(csv.reader(text.splitlines()))
    if len(rows) < 3:
        raise NegdampError(f"{path}: needs a header row and at least two samples")
    header = [h.strip().lower() for h in rows[0]]
    cols: list[int] = []
    for key, names in _NAMES.items():
        found = next((header.index(n) for n in names if n in header), None)
        if found is None:
            if len(header) == 3 and not any(n in header for ns in _NAMES.values() for n in ns):
                found = list(_NAMES).index(key)  # unnamed: time, VO2, VCO2 in that order
            else:
                raise NegdampError(
                    f"{path}: no {key} column in the header {rows[0]} (expected one of {names})"
                )
        cols.append(found)
    data = np.empty((len(rows) - 1, 3))
    for i, row in enumerate(rows[1:], start=2):
        for j, c in enumerate(cols):
            try:
                v = float(row[c])
            except (IndexError, ValueError):
                cell = row[c] if c < len(row) else "(missing)"
                raise NegdampError(
                    f"{path}: line {i}, column {header[c]!r}: {cell!r} is not a number"
                ) from None
            if not np.isfinite(v) or (j > 0 and v < 0):
                raise NegdampError(f"{path}: line {i}, column {header[c]!r}: {v} is out of range")
            data[i - 2, j] = v
    if np.any(np.diff(data[:, 0]) <= 0):
        raise NegdampError(f"{path}: times must increase strictly, line after line")
    return data[:, 0], data[:, 1], data[:, 2]


def trial(path: Path, rest_s: tuple[float, float], last_s: float, mass_kg: float) -> Trial:
    t, vo2, vco2 = read(path)
    walking_from = float(t[-1]) - last_s
    if walking_from > float(t[0]) and not rest_s[1] <= walking_from:  # (too short: below)
        raise NegdampError(
            f"{path}: the rest interval {rest_s[0]:g}–{rest_s[1]:g} s runs into the last "
            f"{last_s:g} s, the walking rate's (the file ends at {float(t[-1]):g} s): give "
            "--rest T0:T1 before the walk"
        )
    try:
        net = metrics.metabolic_cost(t, vo2, vco2, rest=rest_s, last_s=last_s)
    except ValueError as exc:
        raise NegdampError(f"{path}: {exc}") from None
    return Trial(
        path=str(path),
        samples=int(t.size),
        seconds=float(t[-1] - t[0]),
        net_w=net,
        net_w_kg=net / mass_kg,
    )


def change(
    exo: Path,
    noexo: Path,
    *,
    mass_kg: float,
    rest_s: tuple[float, float] = (30.0, 120.0),
    last_s: float = 120.0,
) -> MetabolicChange:
    """MC change of ``exo`` against ``noexo`` (§II-E); each file's own rest interval is its
    resting rate (the paper's protocol starts every trial standing)."""
    e = trial(exo, rest_s, last_s, mass_kg)
    n = trial(noexo, rest_s, last_s, mass_kg)
    if not n.net_w > 0:
        raise NegdampError(
            f"{noexo}: the no-exo net cost is {n.net_w:.1f} W (not above rest): check --rest"
        )
    return MetabolicChange(
        exo=e,
        noexo=n,
        rest_s=rest_s,
        last_s=last_s,
        change_pct=metrics.mc_change_percent(e.net_w, n.net_w),
    )


def write(path: Path, t: np.ndarray, vo2: np.ndarray, vco2: np.ndarray) -> None:
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["time_s", "vo2_l_min", "vco2_l_min"])
        for row in zip(t.tolist(), vo2.tolist(), vco2.tolist(), strict=True):
            w.writerow([f"{row[0]:.3f}", f"{row[1]:.6f}", f"{row[2]:.6f}"])


def write_summary(path: Path, m: MetabolicChange) -> None:
    """The metabolic result as CSV: one row per trial, then the change."""
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["trial", "file", "samples", "seconds", "net_w", "net_w_kg", "change_pct"])
        for name, t in (("exo", m.exo), ("noexo", m.noexo)):
            w.writerow(
                [
                    name,
                    t.path,
                    t.samples,
                    f"{t.seconds:.1f}",
                    f"{t.net_w:.3f}",
                    f"{t.net_w_kg:.4f}",
                    f"{m.change_pct:.3f}" if name == "exo" else "",
                ]
            )
