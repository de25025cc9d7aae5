"""What a test needs from the machine beyond pip's packages (root, Chromium, a system library), and
what happens when it is missing: the test skips, naming what is missing and how to get it, unless
the run says every test must run (TCSM_TESTS_MUST_RUN=1, which .ci/run sets): then it fails with
the same words. CI=true alone does not force anything (GitHub Actions and most CI services set it
on machines that may lack root or a browser)."""

from __future__ import annotations

import importlib
import os
from pathlib import Path
from types import ModuleType
from typing import NoReturn

import pytest

from tcsm.bench.dashboard import CHROMIUM  # Debian's, where the dashboard bench looks too

MUST_RUN = os.environ.get("TCSM_TESTS_MUST_RUN") == "1"


def missing(reason: str) -> NoReturn:
    """Skip with `reason`, or fail with it where every test must run."""
    if MUST_RUN:
        pytest.fail(f"{reason} (TCSM_TESTS_MUST_RUN=1: every test must run here)", pytrace=False)
    pytest.skip(reason)


def chromium() -> str:
    """The path of Debian's Chromium, which the browser tests drive (never a downloaded build)."""
    if not Path(CHROMIUM).exists():
        missing(
            f"Chromium is not installed at {CHROMIUM} (on Debian/Ubuntu: apt-get install -y "
            "chromium)"
        )
    return CHROMIUM


def module(name: str, install: str) -> ModuleType:
    """`name` imported, or the test skipped (failed where every test must run) naming why: not
    installed (`install` says how), or installed but unable to load a system library it links."""
    try:
        return importlib.import_module(name)
    except ModuleNotFoundError as error:
        missing(f"{name} is not installed ({error}): {install}")
    except ImportError as error:
        from tcsm.bench.system_libraries import missing_library_hint

        hint = missing_library_hint(error)  # which Debian package has the library
        missing(f"{name} is installed but cannot load ({error})" + (f": {hint}" if hint else ""))
