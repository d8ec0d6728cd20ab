"""Shared fixtures and the hypothesis profiles (``ci`` is the default; ``dev`` is quicker)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings

settings.register_profile(
    "ci", max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
settings.register_profile("dev", max_examples=50, deadline=None)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

REPO_ROOT = Path(__file__).resolve().parent.parent
SHARED_DATA = REPO_ROOT.parent / "shared" / "data" / "util"


@pytest.fixture
def repo_root() -> Path:
    """The repository's top folder."""
    return REPO_ROOT


@pytest.fixture
def util_data() -> Path:
    """The UTIL dataset folder (not ours to redistribute); skips where it is absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"UTIL dataset not found at {SHARED_DATA} (only on the development machines)")
    return SHARED_DATA


@pytest.fixture(scope="session", autouse=True)
def _compiled_kernels() -> None:
    """Compile (first run after a change) or load the numba kernels once per test process, so
    the daemons the SITL tests start as subprocesses find them cached and start at once."""
    from uwb_companion.pipeline import Pipeline

    Pipeline.warm_up()
