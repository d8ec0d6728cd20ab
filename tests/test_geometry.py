from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from uwb_companion import geometry as g


@pytest.mark.parametrize("count", [4, 5, 6, 8])
def test_thomson_layouts_on_sphere_and_balanced(count: int) -> None:
    p = g.thomson_layout_m(count, 0.25)
    assert p.shape == (count, 3)
    np.testing.assert_allclose(np.linalg.norm(p, axis=1), 0.25)
    # A Thomson solution is balanced: the centroid is the centre.
    np.testing.assert_allclose(p.mean(axis=0), 0.0, atol=1e-12)
    d = np.linalg.norm(p[:, None] - p[None], axis=2) / 0.25
    energy = float(np.sum(1.0 / d[np.triu_indices(count, 1)]))
    known = {4: 3.674234614, 5: 6.474691495, 6: 9.985281374, 8: 19.675287861}
    assert energy == pytest.approx(known[count], abs=1e-6)


def test_layout_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match="count"):
        g.thomson_layout_m(7, 0.25)
    with pytest.raises(ValueError, match="radius_m"):
        g.thomson_layout_m(5, 0.0)


angles = st.floats(min_value=-math.pi, max_value=math.pi)


@given(angles, st.floats(min_value=-1.5, max_value=1.5), angles)
def test_quaternion_matrix_is_rotation(roll: float, pitch: float, yaw: float) -> None:
    r = g.quaternion_to_matrix(g.euler_to_quaternion(roll, pitch, yaw))
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0)


def test_yaw_rotates_forward_to_east() -> None:
    r = g.quaternion_to_matrix(g.euler_to_quaternion(0.0, 0.0, math.pi / 2))
    np.testing.assert_allclose(r @ np.array([1.0, 0, 0]), [0, 1, 0], atol=1e-12)


def test_slerp_endpoints_and_midpoint() -> None:
    q0 = g.euler_to_quaternion(0, 0, 0)
    q1 = g.euler_to_quaternion(0, 0, 1.0)
    np.testing.assert_allclose(g.quaternion_slerp(q0, q1, 0.0), q0, atol=1e-12)
    np.testing.assert_allclose(g.quaternion_slerp(q0, q1, 1.0), q1, atol=1e-12)
    np.testing.assert_allclose(
        g.quaternion_slerp(q0, q1, 0.5), g.euler_to_quaternion(0, 0, 0.5), atol=1e-12
    )


def test_azimuth_elevation() -> None:
    az, el = g.azimuth_elevation_rad(np.array([[0.0, 1.0, 0.0], [1.0, 0.0, -1.0]]))
    np.testing.assert_allclose(az, [math.pi / 2, 0.0])
    np.testing.assert_allclose(el, [0.0, math.pi / 4])
