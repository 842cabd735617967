"""Ellipse features of a sphere: the interaction matrix against finite differences of the exact
projection under small camera motions, and its rank-3 null space."""

from __future__ import annotations

import numpy as np
import pytest

from server.engine.features import (
    depth_from_diameter_m,
    ellipse_interaction_matrix,
    limb_plane,
    project_sphere,
    sphere_center_from_features,
    sphere_interaction_matrix,
)
from server.engine.spatial import exp_twist, invert_transform, skew, transform_points

CASES = [
    (np.array([0.1, 0.2, 2.0]), 0.1),
    (np.array([0.0, 0.0, 0.3]), 0.04),
    (np.array([-0.05, 0.03, 0.5]), 0.038),
    (np.array([0.12, -0.09, 0.25]), 0.035),
]


def _features_after_camera_motion(center, radius, twist, dt):
    """Features once the camera has moved by exp(twist dt): points map as X' = R^T (X - t)."""
    T_old_new = exp_twist(twist, dt)
    moved = transform_points(invert_transform(T_old_new), center)
    return project_sphere(moved, radius)


@pytest.mark.parametrize(("center", "radius"), CASES)
def test_sphere_interaction_matrix_matches_central_differences(center, radius):
    L = sphere_interaction_matrix(center, radius)
    h = 1e-6
    for column in range(6):
        twist = np.zeros(6)
        twist[column] = 1.0
        plus = _features_after_camera_motion(center, radius, twist, h)
        minus = _features_after_camera_motion(center, radius, twist, -h)
        numeric = (plus - minus) / (2 * h)
        scale = np.abs(L).max()
        np.testing.assert_allclose(L[:, column], numeric, rtol=1e-6, atol=1e-6 * scale)


@pytest.mark.parametrize(("center", "radius"), CASES)
def test_null_space_is_rotation_about_the_centre(center, radius):
    L = sphere_interaction_matrix(center, radius)
    assert np.linalg.matrix_rank(L, tol=1e-9 * np.abs(L).max()) == 3
    rng = np.random.default_rng(3)
    for _ in range(5):
        w = rng.normal(size=3)
        # the camera orbits the centre c: its origin moves with v = -w x c = c x w
        v = skew(center) @ w
        np.testing.assert_allclose(L @ np.concatenate([v, w]), 0.0, atol=1e-10)


def test_ellipse_matrix_with_sphere_limb_plane_is_the_sphere_matrix():
    center, radius = CASES[2]
    s = project_sphere(center, radius)
    np.testing.assert_allclose(
        ellipse_interaction_matrix(s, *limb_plane(center, radius)),
        sphere_interaction_matrix(center, radius),
    )


@pytest.mark.parametrize(("center", "radius"), CASES)
def test_centre_recovered_from_features_and_radius(center, radius):
    np.testing.assert_allclose(
        sphere_center_from_features(project_sphere(center, radius), radius), center, rtol=1e-9
    )


def test_paper_depth_formula_is_the_pinhole_approximation():
    # an apple of 76 mm seen 40 px wide at f = 570 px is 1.08 m away
    assert depth_from_diameter_m(570.34, 0.076, 40.0) == pytest.approx(1.0837, rel=1e-4)
    with pytest.raises(ValueError):
        depth_from_diameter_m(570.34, 0.076, 0.0)


def test_camera_inside_sphere_is_an_error():
    with pytest.raises(ValueError):
        limb_plane(np.array([0.0, 0.0, 0.01]), 0.04)
