"""The unit file passes `systemd-analyze verify` (staged root) and scores at most 2.0 on security."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

UNIT = Path(__file__).resolve().parents[1] / "systemd" / "cellctl.service"
ANALYZE = shutil.which("systemd-analyze")
needs_analyze = pytest.mark.skipif(ANALYZE is None, reason="systemd-analyze not installed")


def unit_settings() -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for line in UNIT.read_text().splitlines():
        if "=" in line and not line.startswith(("#", "[")):
            k, _, v = line.partition("=")
            out.setdefault(k.strip(), []).append(v.strip())
    return out


def test_unit_has_what_the_floor_needs() -> None:
    s = unit_settings()
    assert s["Type"] == ["notify"]
    assert s["Restart"] == ["on-failure"]
    assert s["User"] == ["cellctl"]
    assert "WatchdogSec" in s and "StateDirectory" in s and "LogsDirectory" in s
    assert s["ExecStart"][0].endswith("cellctl run --config /etc/cellctl/cellctl.toml")


@needs_analyze
def test_verify_against_staged_root(tmp_path: Path) -> None:
    exec_start = unit_settings()["ExecStart"][0].split()[0]
    binary = tmp_path / exec_start.lstrip("/")
    binary.parent.mkdir(parents=True)
    binary.write_text("#!/bin/sh\n")
    binary.chmod(0o755)
    (tmp_path / "etc/systemd/system").mkdir(parents=True)
    shutil.copy(UNIT, tmp_path / "etc/systemd/system/cellctl.service")
    # The unit's implicit dependencies must exist in the staged tree, as they do on a Debian cell PC.
    lib = tmp_path / "usr/lib/systemd/system"
    lib.mkdir(parents=True)
    for target in (
        "sysinit.target",
        "basic.target",
        "shutdown.target",
        "network.target",
        "network-online.target",
        "multi-user.target",
    ):
        src = Path("/usr/lib/systemd/system") / target
        if not src.exists():
            pytest.skip(f"{src} missing on this machine")
        shutil.copy(src, lib / target)
    res = subprocess.run(
        [ANALYZE, "verify", f"--root={tmp_path}", "/etc/systemd/system/cellctl.service"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert res.returncode == 0, res.stdout + res.stderr


@needs_analyze
def test_security_exposure_at_most_2() -> None:
    res = subprocess.run(
        [ANALYZE, "security", "--offline=yes", "--threshold=20", str(UNIT)], capture_output=True, text=True, timeout=60
    )
    m = re.search(r"Overall exposure level for \S+: (\d+\.\d+)", res.stdout)
    assert m, res.stdout + res.stderr
    assert float(m.group(1)) <= 2.0
    assert res.returncode == 0
