"""The fuzzing bench: every decoder on ≥ 100 000 generated inputs with hypothesis
(:mod:`ground_station.bench.fuzz`), and ten times as many coverage-guided by atheris
(:mod:`ground_station.bench.fuzz_atheris`, a process of its own). Apart from :mod:`fuzz` because
that module needs hypothesis, a dev extra: the other benchmarks run without it."""

from __future__ import annotations

import json
import resource
import subprocess
import sys
import tempfile
from pathlib import Path

from ground_station.bench.common import BenchResult, result
from shared.errors import NegdampError

FUZZ_CASES = 100_000


def bench_fuzz(repeats: int) -> list[BenchResult]:
    """Every decoder on ≥ 100 000 generated inputs (and config loaders on a tenth as many): no
    crash, no hang; each rejection counted by reason."""
    try:
        from ground_station.bench import fuzz  # noqa: PLC0415 (hypothesis: the dev extras)
    except ImportError as exc:
        raise NegdampError(
            f"the fuzz bench needs hypothesis (pip install -e '.[dev]'): {exc}"
        ) from None
    with tempfile.TemporaryDirectory(prefix="negdamp-fuzz-") as tmp:
        out = fuzz.run(FUZZ_CASES, Path(tmp))
    hyp = _fuzz_result(
        f"fuzzing: {out['decoder_inputs']} decoder inputs, {out['config_inputs']} config files",
        out["seconds"],
        out["decoder_verdicts"],
        out["decoder_inputs"] >= FUZZ_CASES,
    )
    return [hyp, _atheris(10 * FUZZ_CASES)]


def _fuzz_result(name: str, seconds: float, verdicts: dict[str, int], ok: bool) -> BenchResult:
    return result(
        name,
        seconds,
        "s",
        "verdicts: " + ", ".join(f"{k} {n}" for k, n in sorted(verdicts.items())),
        target="no crash, no hang; every rejection with a reason",
        ok=ok,
    )


RSS_HEADROOM_MB = 2048
"""How far above the bench process's own peak the fuzzing process may grow (libFuzzer's
``-rss_limit_mb``, whose default is 2048 MB in all)."""


def rss_limit_mb() -> int:
    """libFuzzer's memory limit for a child of this process. Linux carries a process's peak RSS
    (``getrusage``'s ``ru_maxrss``, which libFuzzer checks) across fork and exec, so the child
    starts at this process's peak: after the recording and fleet benches ~2.6 GB, over libFuzzer's
    2 GB default before the first input (a whole ``negdamp bench`` ended there). The limit is that
    peak plus :data:`RSS_HEADROOM_MB`, so a leak of that size is still libFuzzer's finding."""
    peak_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # kilobytes on Linux
    return peak_kb // 1024 + RSS_HEADROOM_MB


def _atheris(runs: int) -> BenchResult:
    """Coverage-guided (libFuzzer) over every decoder, ``runs`` inputs, in a process of its own."""
    with tempfile.TemporaryDirectory(prefix="negdamp-atheris-") as tmp:
        out = Path(tmp) / "atheris.json"
        proc = subprocess.run(
            [sys.executable, "-m", "ground_station.bench.fuzz_atheris", str(out), f"-runs={runs}",
             "-max_len=4096", "-seed=1", f"-rss_limit_mb={rss_limit_mb()}",
             f"-artifact_prefix={tmp}/"],
            capture_output=True, text=True, timeout=3600, check=False,
        )  # fmt: skip
        if proc.returncode != 0:
            raise NegdampError(f"atheris found a failing input: {proc.stderr[-2000:]}")
        got = json.loads(out.read_text())
    return _fuzz_result(
        f"coverage-guided fuzzing (atheris): {got['inputs']} decoder inputs",
        got["seconds"],
        got["verdicts"],
        got["inputs"] >= runs,
    )
