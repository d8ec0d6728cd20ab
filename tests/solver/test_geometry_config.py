"""``geometry.receivers_from_config`` / ``offsets_from_config``."""

from __future__ import annotations

import numpy as np

from uwb_companion.config import ReceiversConfig
from uwb_companion.geometry import offsets_from_config, receivers_from_config, thomson_layout_m


def test_receivers_and_offsets_from_layout() -> None:
    cfg = ReceiversConfig(count=6, radius_m=0.4)
    np.testing.assert_allclose(receivers_from_config(cfg), thomson_layout_m(6, 0.4))
    np.testing.assert_array_equal(offsets_from_config(cfg), np.zeros(6))


def test_receivers_and_offsets_explicit() -> None:
    pos = ((0.1, 0.0, 0.0), (0.0, 0.2, 0.0), (0.0, 0.0, 0.3), (-0.1, -0.1, -0.1))
    cfg = ReceiversConfig(count=4, positions_m=pos, offsets_ticks=(1.0, 2.0, 3.0, 4.0))
    got = receivers_from_config(cfg)
    assert got.shape == (4, 3)
    np.testing.assert_array_equal(got, np.array(pos))
    np.testing.assert_array_equal(offsets_from_config(cfg), [1.0, 2.0, 3.0, 4.0])
