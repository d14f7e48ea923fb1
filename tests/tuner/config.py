"""Tuners for the tests: each test states the settings it is about, on a base that is the paper's
optimizer (one TPE study over all history, no trust region), whatever the shipped default."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import msgspec

from ground_station.tuner.tuner import Tuner
from shared.config import TunerAnchor, TunerConfig, TunerStrategy

PAPER = TunerConfig(
    strategy=TunerStrategy.PAPER,
    history=24,
    max_step=None,
    anchor=TunerAnchor.MODEL,
    warm_start=(2.3, 1.0, 2.5),
)
"""The base of the tests' tuners (β in [1, 2.5], seed 0, 10 random start-up trials; for the
trust-region strategies, the quadratic anchor and the paper's β then the bounds to start)."""
KEYWORDS = ("sampler", "candidates", "defer_sync")
"""What the tuner takes beside its TunerConfig."""


def tuner_config(**settings: Any) -> TunerConfig:
    """:data:`PAPER` with ``settings`` replaced (not validated: the tuner checks them)."""
    return msgspec.structs.replace(PAPER, **settings)


def open_tuner(study_dir: Path, device: str, user: str, **kw: Any) -> Tuner:
    """A tuner with TunerConfig settings and the tuner's own keywords mixed in ``kw``."""
    extra = {k: kw.pop(k) for k in KEYWORDS if k in kw}
    return Tuner(study_dir, device, user, tuner_config(**kw), **extra)
