"""The systemd units pass `systemd-analyze verify` with no output at all.

systemd only warns (exit 0) on a misspelt key, so any stderr output is a failure. The
installed unit's ExecStart (/usr/local/bin/rigd) does not exist here, and verify checks
that, so a copy of the unit runs this interpreter's `-m rigd.cli` instead.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
UNITS = ROOT / "systemd"
ANALYZE = shutil.which("systemd-analyze")

needs_analyze = pytest.mark.skipif(
    ANALYZE is None, reason="systemd-analyze not installed (Debian package `systemd`)"
)


def _copy_units(tmp_path: Path, *, typo: bool = False) -> list[Path]:
    exe = Path(sys.executable).resolve()
    text = (UNITS / "rigd.service").read_text()
    assert "ExecStart=/usr/local/bin/rigd run --config /etc/rigd/rig.toml" in text
    text = text.replace("ExecStart=/usr/local/bin/rigd", f"ExecStart={exe} -m rigd.cli")
    if typo:
        text = text.replace("WatchdogSec=", "WatchdogSecs=")
    unit = tmp_path / "rigd.service"
    unit.write_text(text)
    can = tmp_path / "rigd-can.service"
    shutil.copy(UNITS / "rigd-can.service", can)
    return [unit, can]


def _verify(units: list[Path]) -> subprocess.CompletedProcess[str]:
    assert ANALYZE is not None
    return subprocess.run(
        [ANALYZE, "verify", *map(str, units)],
        capture_output=True, text=True, timeout=60, check=False,
    )


@needs_analyze
def test_units_verify_without_any_output(tmp_path: Path) -> None:
    res = _verify(_copy_units(tmp_path))
    assert res.stderr == "", res.stderr
    assert res.returncode == 0


@needs_analyze
def test_a_misspelt_key_is_caught(tmp_path: Path) -> None:
    # the check above must be able to fail: systemd merely warns on unknown keys
    res = _verify(_copy_units(tmp_path, typo=True))
    assert "WatchdogSecs" in res.stderr


def test_unit_keeps_the_required_settings() -> None:
    text = (UNITS / "rigd.service").read_text()
    settings = {line.split("=", 1)[0]: line.split("=", 1)[1]
                for line in text.splitlines() if "=" in line and not line.startswith("#")}
    assert settings["Type"] == "notify"
    assert settings["NotifyAccess"] == "main"
    assert settings["Restart"] == "on-failure"
    assert settings["User"] == "rigd"
    assert "AF_CAN" in settings["RestrictAddressFamilies"]
    assert "dialout" in settings["SupplementaryGroups"]
    assert settings["WatchdogSec"]
