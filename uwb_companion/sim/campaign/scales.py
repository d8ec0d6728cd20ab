"""Campaign scales: how densely a campaign samples (``smoke``, ``quick``, ``full``).

Stage: simulation (pure values). A :class:`CampaignScale` holds the packet, centre and grid
counts of every figure; :data:`SCALES` is the table the ``--scale`` choices derive from.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

__all__ = ["SCALES", "CampaignScale"]


@dataclass(frozen=True, slots=True, kw_only=True)
class CampaignScale:
    """How densely a campaign samples. ``*_nm`` counts apply to the per-packet Nelder-Mead."""

    name: str
    distances_m: tuple[float, ...]
    average_packets: int
    average_packets_nm: int
    deltas_m: tuple[float, ...]
    maxmin_centres: int
    maxmin_samples: int
    maxmin_centres_nm: int
    maxmin_samples_nm: int
    slice_points: int
    slice_grid: int
    slice_delta_m: float
    slice_search: int
    tracker_distances_m: tuple[float, ...]
    tracker_positions: int
    tracker_packets: tuple[int, ...]
    tracker_rate_hz: float = 10.0
    hover_std_m: float = 0.05
    chunk_packets: int = 50_000
    chunk_packets_nm: int = 1_000
    cost_batch: int = 20_000
    cost_single: int = 300
    cost_nm: int = 100

    def __post_init__(self) -> None:
        if not self.distances_m or min(self.distances_m) <= 0:
            raise ValueError(f"scale {self.name}: distances_m must be > 0, got {self.distances_m}")
        if any(d <= 0 for d in self.deltas_m):
            raise ValueError(f"scale {self.name}: deltas_m must be > 0, got {self.deltas_m}")
        if list(self.deltas_m) != sorted(self.deltas_m):
            raise ValueError(f"scale {self.name}: deltas_m must increase, got {self.deltas_m}")
        for f in ("maxmin_samples", "maxmin_samples_nm"):
            if getattr(self, f) < 2:
                raise ValueError(f"scale {self.name}: {f} must be >= 2, got {getattr(self, f)}")
        if not self.tracker_packets or min(self.tracker_packets) < 1:
            raise ValueError(f"scale {self.name}: tracker_packets must be >= 1")


_FIG11_D: Final = tuple(round(0.25 * k, 2) for k in range(1, 41))  # ]0, 10] m, 0.25 m steps
_DELTAS: Final = (0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5)

SCALES: Final[dict[str, CampaignScale]] = {
    # For the tests: a few thousand packets in all, under a minute on one core.
    "smoke": CampaignScale(
        name="smoke",
        distances_m=(0.5, 2.0, 5.0, 10.0),
        average_packets=200,
        average_packets_nm=15,
        deltas_m=(0.01, 0.1),
        maxmin_centres=40,
        maxmin_samples=8,
        maxmin_centres_nm=6,
        maxmin_samples_nm=4,
        slice_points=1,
        slice_grid=5,
        slice_delta_m=0.005,
        slice_search=40,
        tracker_distances_m=(2.0, 8.0),
        tracker_positions=10,
        tracker_packets=(5, 10),
        chunk_packets=2_000,
        chunk_packets_nm=100,
        cost_batch=2_000,
        cost_single=30,
        cost_nm=10,
    ),
    # A look in a couple of minutes.
    "quick": CampaignScale(
        name="quick",
        distances_m=tuple(round(0.5 * k, 2) for k in range(1, 21)),
        average_packets=1_000,
        average_packets_nm=30,
        deltas_m=_DELTAS,
        maxmin_centres=500,
        maxmin_samples=16,
        maxmin_centres_nm=20,
        maxmin_samples_nm=6,
        slice_points=2,
        slice_grid=15,
        slice_delta_m=0.005,
        slice_search=300,
        tracker_distances_m=(1.0, 2.0, 4.0, 6.0, 8.0, 10.0),
        tracker_positions=40,
        tracker_packets=(10, 20, 50),
    ),
    # The measured campaign, sized to finish in ~10-15 min on the 2 cores of the development
    # machine: Nelder-Mead costs ~7 ms per packet there (scipy, one packet at a time), the
    # default solver ~30 µs batched, so the Nelder-Mead counts are the smaller ones.
    "full": CampaignScale(
        name="full",
        distances_m=_FIG11_D,
        average_packets=5_000,
        average_packets_nm=200,
        deltas_m=_DELTAS,
        maxmin_centres=4_000,
        maxmin_samples=24,
        maxmin_centres_nm=150,
        maxmin_samples_nm=8,
        slice_points=4,
        slice_grid=25,
        slice_delta_m=0.005,
        slice_search=1_500,
        tracker_distances_m=(0.5, 1.0, 2.0, 3.0, 4.0, 6.0, 8.0, 10.0),
        tracker_positions=50,
        tracker_packets=(10, 20, 50),
    ),
}
