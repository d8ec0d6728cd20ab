"""Track factories for the output tests."""

from __future__ import annotations

import numpy as np

from uwb_companion.model import Track


def make_track(
    emitter_id: int,
    position_body_m: tuple[float, float, float],
    *,
    host_time_ns: int = 0,
    range_std_m: float = 0.5,
    angle_std_rad: float = 0.02,
    range_valid: bool = True,
    coasting: bool = False,
    last_update_ns: int | None = None,
    range_lower_m: float | None = None,
) -> Track:
    """A track at ``position_body_m`` (FRD) with an isotropic-ish covariance.

    ``range_lower_m`` defaults to ``max(r - 2·range_std, 0)`` (what the tracker's bound is for a
    Gaussian range at about 0.98); pass it to test the bound itself.
    """
    p = np.asarray(position_body_m, dtype=np.float64)
    r = float(np.linalg.norm(p))
    cov = np.diag([range_std_m**2, (r * angle_std_rad) ** 2, (r * angle_std_rad) ** 2])
    return Track(
        emitter_id=emitter_id,
        host_time_ns=host_time_ns,
        position_body_m=p,
        covariance_body_m2=cov,
        position_ned_m=p.copy(),
        covariance_ned_m2=cov.copy(),
        range_m=r,
        range_std_m=range_std_m,
        angle_std_rad=angle_std_rad,
        range_valid=range_valid,
        coasting=coasting,
        packets_fused=10,
        receivers_used=5,
        last_update_ns=host_time_ns if last_update_ns is None else last_update_ns,
        range_lower_m=max(r - 2.0 * range_std_m, 0.0) if range_lower_m is None else range_lower_m,
    )
