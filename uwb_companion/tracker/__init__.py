"""Stage 4: per-neighbour tracking and fusion (solver ``Solutions`` -> ``Track``).

Pure and synchronous (no clocks, no asyncio). See ``docs/tracker.md`` for the filter, what each
range source adds, and the measured figures. ``warm_up()`` compiles (or loads) the compiled
kernels before the first packet.
"""

from __future__ import annotations

from uwb_companion.tracker.tracker import Tracker, warm_up

__all__ = ["Tracker", "warm_up"]
