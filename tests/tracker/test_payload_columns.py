"""``kernels.payload_columns`` (the payload checks of ``Tracker.update``, compiled) against
the numpy expression it replaced, on columns with every kind of bad value."""

from __future__ import annotations

import math

import numpy as np

from uwb_companion.model import NeighbourStateFlag
from uwb_companion.tracker import kernels as kn

_ALT = int(NeighbourStateFlag.ALTITUDE_VALID)
_VEL = int(NeighbourStateFlag.VELOCITY_VALID)


def test_payload_columns_match_the_numpy_reference() -> None:
    rng = np.random.default_rng(11)
    n = 4000
    present = rng.random(n) < 0.8
    flags = rng.integers(0, 8, n).astype(np.int64)
    age = rng.integers(0, 1000, n).astype(np.int64)
    odd = np.array([math.nan, math.inf, -math.inf, 1e6, -1e6 + 1.0, 999.9, 1e3, -1e3, 0.0])
    alt = rng.normal(100.0, 5e5, n)
    vel = rng.normal(0.0, 600.0, (n, 3))
    mask = rng.random((n, 3)) < 0.1
    vel[mask] = rng.choice(odd, int(np.count_nonzero(mask)))
    alt_mask = rng.random(n) < 0.2
    alt[alt_mask] = rng.choice(odd, int(np.count_nonzero(alt_mask)))
    max_age = 500
    got_alt, got_vel, stale = kn.payload_columns(present, flags, alt, vel, age, max_age)
    # the numpy expression of Tracker._payload_arrays before it was compiled (fe13dc7)
    fresh = present & (age <= max_age)
    alt_ok = fresh & ((flags & _ALT) != 0) & np.isfinite(alt) & (np.abs(alt) < 1e6)
    want_alt = np.where(alt_ok, alt, math.nan)
    vel_ok = fresh & ((flags & _VEL) != 0) & np.all(np.isfinite(vel) & (np.abs(vel) < 1e3), axis=1)
    want_vel = np.where(vel_ok[:, None], vel, math.nan)
    assert stale == int(np.count_nonzero(present)) - int(np.count_nonzero(fresh))
    assert stale > 0
    assert got_alt.tobytes() == want_alt.tobytes()
    assert got_vel.tobytes() == want_vel.tobytes()
    assert np.count_nonzero(alt_ok) > 100
    assert np.count_nonzero(vel_ok) > 100
