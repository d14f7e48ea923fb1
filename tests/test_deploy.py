"""Deployment: systemd units (and, with the security configuration, TLS sessions)."""

from __future__ import annotations

import configparser
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
UNITS = ("negdamp-device.service", "negdamp-ground.service", "negdamp-router.service")


def _unit(path: Path) -> configparser.ConfigParser:
    cp = configparser.ConfigParser(strict=False, interpolation=None)
    cp.optionxform = str  # type: ignore[assignment,method-assign]
    cp.read(path)
    return cp


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="needs systemd-analyze")
def test_systemd_units_install_and_verify_cleanly(tmp_path: Path) -> None:
    proc = subprocess.run(
        [str(ROOT / "deploy" / "systemd" / "install.sh"), str(ROOT), str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert proc.stderr == ""  # systemd-analyze prints even the warnings it only ignores
    paths = [tmp_path / u for u in UNITS]
    verify = subprocess.run(
        ["systemd-analyze", "verify", *map(str, paths)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert verify.returncode == 0, verify.stderr
    assert verify.stderr == "", verify.stderr
    dev = _unit(tmp_path / "negdamp-device.service")["Service"]
    assert dev["ExecStart"].startswith(f"{ROOT}/.venv/bin/negdamp device ")
    assert "--realtime auto" in dev["ExecStart"]
    assert dev["KillSignal"] == "SIGINT"  # the device slews torque to zero on SIGINT
    assert dev["Restart"] == "on-failure"
    assert dev["LimitRTPRIO"] == "90"
    assert dev["LimitMEMLOCK"] == "infinity"
    assert dev["CPUAffinity"] == "1"
    env = [
        line
        for line in (tmp_path / "negdamp-device.service").read_text().splitlines()
        if line.startswith("Environment=")
    ]
    assert any("OMP_NUM_THREADS=1" in e and "OPENBLAS_NUM_THREADS=1" in e for e in env), env


def test_install_script_refuses_a_prefix_without_negdamp(tmp_path: Path) -> None:
    proc = subprocess.run(
        [str(ROOT / "deploy" / "systemd" / "install.sh"), str(tmp_path), str(tmp_path / "u")],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert proc.returncode == 2
    assert "not found" in proc.stderr
