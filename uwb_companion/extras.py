"""Optional dependencies: what needs an extra, and the message when it is absent.

Stage: shell helper (no I/O). The companion computer installs the core only; plotting
(matplotlib, and pillow / fonttools / kiwisolver with it) and progress bars (tqdm) are the
``[analysis]`` extra, used by ``campaign`` (figures, progress) and ``calibrate --plot``. Those
commands call :func:`require_analysis` before any work, so a missing extra is one clear line
(exit 1), not a traceback after a long campaign.
"""

from __future__ import annotations

import importlib.util

from uwb_companion.errors import UwbCompanionError

__all__ = ["ANALYSIS_MODULES", "MissingExtraError", "require_analysis"]

ANALYSIS_MODULES: tuple[str, ...] = ("matplotlib", "tqdm")
"""The modules of the ``[analysis]`` extra (imported lazily by the commands that use them)."""


class MissingExtraError(UwbCompanionError):
    """An optional dependency is not installed; the message says which extra to install."""


def _installed(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):  # a parent package missing, a broken entry
        return False


def require_analysis(feature: str, modules: tuple[str, ...] = ANALYSIS_MODULES) -> None:
    """Raise :class:`MissingExtraError` naming ``feature`` when a module it needs is absent."""
    missing = [m for m in modules if not _installed(m)]
    if missing:
        raise MissingExtraError(
            f"{feature} needs {', '.join(missing)}, from the [analysis] extra (not part of the "
            "core install for the companion computer): pip install 'uwb-companion[analysis]' "
            "(from a checkout: .venv/bin/pip install -e '.[analysis]')"
        )
