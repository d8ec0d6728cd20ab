"""Stage 5: ``Track`` -> MAVLink field values, and the dialect (pure).

``dialect`` is the pymavlink module generated from ``uwb_companion.xml`` (MAVLink 2; it includes
ardupilotmega.xml). Use its ``MAVLink(None, srcSystem, srcComponent)`` as a pure codec: never
``pymavlink.mavutil``. The rest of this package is pure and clock-free (time is an argument):

- :mod:`.messages`: message builders from tracks (OBSTACLE_DISTANCE_3D, OBSTACLE_DISTANCE,
  UWB_NEIGHBOUR), the distance sent (the track's lower confidence bound) and the 72-bin map;
- :mod:`.scheduler`: the outputs table (``OUTPUTS``: message, config section, shape, builders),
  output rates, the link budget in bytes/s, nearest first, drop counting;
- :mod:`.timesync`: the offset to the autopilot's boot clock from TIMESYNC;
- :mod:`.statustext`: STATUSTEXT rate limiting and chunking.
"""

from __future__ import annotations

from uwb_companion.outputs import _dialect as dialect
from uwb_companion.outputs.messages import (
    DIALECT_VERSION,
    MIN_DISTANCE_MARGIN_M,
    OBSTACLE_BIN_DEG,
    OBSTACLE_BINS,
    bin_half_width_rad,
    distance_sent_m,
    obstacle_distance,
    obstacle_distance_3d,
    obstacle_distance_3d_keepalive,
    obstacle_distance_bins_cm,
    threat_order,
    uwb_neighbour,
)
from uwb_companion.outputs.scheduler import (
    OUTPUTS,
    OutputKind,
    OutputScheduler,
    OutputSpec,
    ScheduledMessage,
    enabled_rates_hz,
)
from uwb_companion.outputs.statustext import StatustextLimiter, statustext_messages
from uwb_companion.outputs.timesync import TimesyncEstimator

__all__ = [
    "DIALECT_VERSION",
    "MIN_DISTANCE_MARGIN_M",
    "OBSTACLE_BINS",
    "OBSTACLE_BIN_DEG",
    "OUTPUTS",
    "OutputKind",
    "OutputScheduler",
    "OutputSpec",
    "ScheduledMessage",
    "StatustextLimiter",
    "TimesyncEstimator",
    "bin_half_width_rad",
    "dialect",
    "distance_sent_m",
    "enabled_rates_hz",
    "obstacle_distance",
    "obstacle_distance_3d",
    "obstacle_distance_3d_keepalive",
    "obstacle_distance_bins_cm",
    "statustext_messages",
    "threat_order",
    "uwb_neighbour",
]
