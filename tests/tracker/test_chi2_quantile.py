"""The tracker's gate quantiles without scipy.stats (a 68 MB import for three numbers)."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.stats import chi2

from uwb_companion.tracker.tracker import chi2_quantile


@given(st.floats(1e-6, 1 - 1e-9), st.sampled_from([1, 2, 3]))
def test_equals_scipy(p: float, dof: int) -> None:
    assert chi2_quantile(p, dof) == pytest.approx(float(chi2.ppf(p, dof)), rel=1e-9, abs=1e-12)


@pytest.mark.parametrize(("p", "dof"), [(0.0, 1), (1.0, 2), (0.5, 4)])
def test_refuses_what_it_cannot_answer(p: float, dof: int) -> None:
    with pytest.raises(ValueError, match="chi2_quantile"):
        chi2_quantile(p, dof)


def test_the_daemon_does_not_import_scipy_stats_or_optimize() -> None:
    import subprocess
    import sys

    code = (
        "import sys, uwb_companion.daemon; "
        "print(sorted(m for m in ('scipy.stats', 'scipy.optimize') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
