"""Headless Chromium for the page tests (tests/viz/test_render.py, tests/viz/test_report.py).

`make install` installs Debian's `chromium` (as root; it prints the command otherwise); a test that needs
it is skipped, naming the package, only where it is absent, and fails instead under CI (CI=true), whose
`make install` runs as root. The flags keep Chromium off the network
(this machine has none; without them it tries to reach Google's update and sync services) and in
software WebGL (SwiftShader), which Brax's viewer needs.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import pytest

FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--enable-unsafe-swiftshader",
]


def missing_system_package(what: str) -> None:
    """Skip, naming the package; under CI (CI=true) fail instead: `make install` must have installed it."""
    if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
        pytest.fail(f"{what}; CI runs `make install`, which installs it as root, so this must not happen")
    pytest.skip(what)


def chromium() -> str:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    missing_system_package(
        "headless Chromium is not installed (Debian: apt-get install chromium; `make install` does it)"
    )
    raise AssertionError("unreachable")


def run(page: Path, *args: str, budget_ms: int = 8000, timeout: float = 180) -> str:
    """Chromium's stdout for `page` opened as a file:// URL with `args` (e.g. --dump-dom)."""
    with tempfile.TemporaryDirectory(prefix="cpig_chromium_") as profile:
        cmd = [chromium(), *FLAGS, f"--user-data-dir={profile}", f"--virtual-time-budget={budget_ms}", *args]
        proc = subprocess.run(
            [*cmd, page.resolve().as_uri()], capture_output=True, text=True, timeout=timeout, check=False
        )
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stdout


def dump_dom(page: Path, budget_ms: int = 8000) -> str:
    return run(page, "--dump-dom", budget_ms=budget_ms)


def screenshot(page: Path, out: Path, size: tuple[int, int] = (1000, 1400)) -> Path:
    run(page, f"--screenshot={out}", f"--window-size={size[0]},{size[1]}", "--hide-scrollbars")
    assert out.exists(), f"Chromium wrote no screenshot {out}"
    return out
