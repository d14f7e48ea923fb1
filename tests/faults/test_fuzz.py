"""Fuzzing in CI: a short run of every decoder and loader (``negdamp bench --only fuzz`` runs
≥ 100 000 cases)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from ground_station.bench import fuzz
from shared import protocol


def test_decoders_and_loaders_only_ever_accept_or_reject_with_a_reason(tmp_path: Path) -> None:
    out = fuzz.run(1500, tmp_path)
    v = out["decoder_verdicts"]
    assert out["decoder_inputs"] >= 1500
    # Both verdicts happen (the fuzzer reaches valid messages and many kinds of invalid ones).
    assert v.get("accepted", 0) > 0
    assert {"malformed", "schema"} <= set(v), v
    assert out["config_verdicts"].get("rejected", 0) > 0


# Found by the atheris fuzzer: invalid UTF-8 in an object key made msgspec raise
# UnicodeDecodeError, which no decoder caught — on cmd/beta, an exception in the device's loop.
BAD_KEY = b'{"ep\xf8ch":1,"mode":"stop","v":1,"seq":1,"t_mono_s":1.0}'


@pytest.mark.parametrize("kind", sorted(fuzz.CODECS))
def test_invalid_utf8_in_a_key_is_rejected_as_malformed(kind: str) -> None:
    with pytest.raises(protocol.Rejected) as err:
        fuzz.CODECS[kind].decode(BAD_KEY)
    assert err.value.reason == protocol.Reason.MALFORMED


def test_coverage_guided_fuzzing_finds_no_crash(tmp_path: Path) -> None:
    """A short atheris (libFuzzer) run over every decoder from valid seeds; the bench runs
    100 000 inputs. libFuzzer exits non-zero on any exception or crash."""
    out = tmp_path / "atheris.json"
    proc = subprocess.run(
        [sys.executable, "-m", "ground_station.bench.fuzz_atheris", str(out), "-runs=3000",
         "-max_len=4096", "-seed=1", f"-artifact_prefix={tmp_path}/"],
        capture_output=True, text=True, timeout=120, check=False,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = json.loads(out.read_text())
    assert got["inputs"] >= 3000
    assert got["verdicts"].get("accepted", 0) > 0
    assert {"malformed", "schema"} <= set(got["verdicts"]), got
    # The corpus (seeds, then what libFuzzer kept) is beside the report, in the caller's folder,
    # so nothing is left in the system's temporary folder.
    corpus = tmp_path / "atheris-corpus"
    assert any(p.name.startswith("seed-") for p in corpus.iterdir())


CHILD = """
import subprocess, sys
from ground_station.bench import fuzz_bench
ballast = b"\\x01" * (600 << 20)  # a peak RSS of 600 MB, as a bench process has after others
fuzz_bench.RSS_HEADROOM_MB = 100
plain = subprocess.run(
    [sys.executable, "-m", "ground_station.bench.fuzz_atheris", sys.argv[1] + "/plain.json",
     "-runs=300000", "-rss_limit_mb=300", "-artifact_prefix=" + sys.argv[1] + "/"],
    capture_output=True, text=True, timeout=120, check=False,
)
print("plain", plain.returncode, "out-of-memory" in plain.stderr)
print("bench", fuzz_bench._atheris(300000).ok)
"""


def test_the_fuzzing_process_is_not_charged_the_bench_process_peak_memory(tmp_path: Path) -> None:
    """Linux hands a process's peak RSS down through fork and exec, and libFuzzer checks it: from
    a bench process at 600 MB a 300 MB limit fails before any input is tried (a whole ``negdamp
    bench`` ended so at 2.6 GB against the 2 GB default), while the bench's limit (its own peak
    plus headroom) lets the run through."""
    proc = subprocess.run(
        [sys.executable, "-c", CHILD, str(tmp_path)],
        capture_output=True, text=True, timeout=240, check=False,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = dict(line.split(" ", 1) for line in proc.stdout.splitlines())
    assert lines["plain"] != "0 False", proc.stdout  # the inherited peak is over 300 MB
    assert lines["plain"].endswith("True"), proc.stdout
    assert lines["bench"] == "True", proc.stdout
