"""Ellipse-moment features of a sphere's image (Chaumette 2004; ViSP >= 3.4 convention).

Features s = (xg, yg, n20, n11, n02) in normalised image coordinates: the ellipse centroid and its
centred second-order moments divided by the area. For an ellipse of semi-axes A1 >= A2 and
orientation theta: n20 = (A1^2 cos^2 + A2^2 sin^2) / 4, n11 = (A1^2 - A2^2) sin cos / 4,
n02 = (A1^2 sin^2 + A2^2 cos^2) / 4.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from server.engine.camera import CameraIntrinsics


@dataclass(frozen=True)
class Ellipse:
    """An image ellipse: centre, semi-axes (major >= minor) and orientation of the major axis
    from the image x axis (rad, in (-pi/2, pi/2]); units are those of the coordinates used."""

    xc: float
    yc: float
    semi_major: float
    semi_minor: float
    angle_rad: float

    def moments(self) -> np.ndarray:
        """(n20, n11, n02): centred second-order moments normalised by area."""
        c, s = np.cos(self.angle_rad), np.sin(self.angle_rad)
        a2, b2 = self.semi_major**2, self.semi_minor**2
        return np.array(
            [
                (a2 * c * c + b2 * s * s) / 4.0,
                (a2 - b2) * s * c / 4.0,
                (a2 * s * s + b2 * c * c) / 4.0,
            ]
        )

    def features(self) -> np.ndarray:
        """The feature vector (xc, yc, n20, n11, n02)."""
        return np.concatenate([[self.xc, self.yc], self.moments()])

    def boundary(self, n_points: int) -> np.ndarray:
        """``n_points`` points (n, 2) evenly spaced in parameter around the ellipse."""
        t = np.linspace(0.0, 2.0 * np.pi, n_points, endpoint=False)
        c, s = np.cos(self.angle_rad), np.sin(self.angle_rad)
        px = self.semi_major * np.cos(t)
        py = self.semi_minor * np.sin(t)
        return np.column_stack([self.xc + c * px - s * py, self.yc + s * px + c * py])

    def area(self) -> float:
        """Area in squared units of the coordinates."""
        return float(np.pi * self.semi_major * self.semi_minor)

    def contains(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Boolean mask of the points strictly inside the ellipse."""
        c, s = np.cos(self.angle_rad), np.sin(self.angle_rad)
        dx, dy = np.asarray(x) - self.xc, np.asarray(y) - self.yc
        along = (c * dx + s * dy) / self.semi_major
        across = (-s * dx + c * dy) / self.semi_minor
        return along * along + across * across < 1.0


def ellipse_from_features(features: np.ndarray) -> Ellipse:
    """Invert :meth:`Ellipse.features`: semi-axes and angle from (xc, yc, n20, n11, n02)."""
    xc, yc, n20, n11, n02 = (float(v) for v in features)
    cov = 4.0 * np.array([[n20, n11], [n11, n02]])
    eigenvalues, eigenvectors = np.linalg.eigh(cov)
    if eigenvalues[0] <= 0.0:
        raise ValueError(f"moments do not describe an ellipse: {features}")
    angle = axis_angle_rad(eigenvectors[:, 1])
    return Ellipse(xc, yc, float(np.sqrt(eigenvalues[1])), float(np.sqrt(eigenvalues[0])), angle)


def axis_angle_rad(direction: np.ndarray) -> float:
    """Angle (rad) of an undirected axis from the image x axis, in (-pi/2, pi/2]: an ellipse's
    orientation is defined only modulo pi."""
    angle = float(np.arctan2(direction[1], direction[0]))
    if angle <= -np.pi / 2:
        angle += np.pi
    elif angle > np.pi / 2:
        angle -= np.pi
    return angle


def project_sphere(center_cam: np.ndarray, radius: float) -> np.ndarray:
    """Features (xg, yg, n20, n11, n02), normalised coordinates, of a sphere's image.

    ``center_cam`` is the sphere centre in the camera frame (m), ``radius`` in m. Raises
    ValueError when the camera is inside the sphere or the sphere is not in front of it.
    """
    X0, Y0, Z0 = (float(v) for v in center_cam)
    s2 = Z0 * Z0 - radius * radius
    if radius <= 0.0 or Z0 <= 0.0 or s2 <= 0.0:
        raise ValueError(
            f"sphere (centre {center_cam}, radius {radius}) does not project to an ellipse"
        )
    k = radius * radius / (4.0 * s2 * s2)
    return np.array(
        [X0 * Z0 / s2, Y0 * Z0 / s2, k * (s2 + X0 * X0), k * X0 * Y0, k * (s2 + Y0 * Y0)]
    )


def sphere_image_ellipse_px(
    center_cam: np.ndarray, radius: float, intrinsics: CameraIntrinsics
) -> Ellipse:
    """The exact image ellipse (in pixels) of a sphere seen by a pinhole camera."""
    s = project_sphere(center_cam, radius)
    uv = intrinsics.to_pixels(s[:2])
    moments_px = intrinsics.moments_to_pixels(*s[2:])
    return ellipse_from_features(np.concatenate([uv, moments_px]))


def limb_plane(center_cam: np.ndarray, radius: float) -> tuple[float, float, float]:
    """(A, B, C) of the plane of a sphere's limb (the circle the camera sees as its outline):
    1/Z = A x + B y + C on the limb, in normalised coordinates (1/m).

    For a sphere K = X0^2 + Y0^2 + Z0^2 - R^2 and (A, B, C) = (X0, Y0, Z0) / K (Chaumette 2004).
    """
    center = np.asarray(center_cam, dtype=float)
    k = float(center @ center - radius * radius)
    if k <= 0.0:
        raise ValueError(f"camera inside the sphere (centre {center}, radius {radius} m)")
    A, B, C = center / k
    return float(A), float(B), float(C)


def ellipse_interaction_matrix(features: np.ndarray, A: float, B: float, C: float) -> np.ndarray:
    """Interaction matrix (5, 6) of the ellipse features (xg, yg, n20, n11, n02), normalised.

    Columns are the camera's twist (vx, vy, vz, wx, wy, wz) in the camera frame, so that
    ds/dt = L @ v_cam. ``A, B, C`` describe the limb plane (see :func:`limb_plane`); for a
    measured ellipse they come from the depth estimate. Chaumette, IEEE T-RO 2004, eqs. 14 and 26,
    in the ViSP >= 3.4 convention (moments divided by the area).
    """
    xg, yg, n20, n11, n02 = (float(v) for v in features)
    zi = A * xg + B * yg + C
    return np.array(
        [
            [
                -zi,
                0.0,
                xg * zi + 4.0 * (A * n20 + B * n11),
                xg * yg + 4.0 * n11,
                -(1.0 + xg * xg + 4.0 * n20),
                yg,
            ],
            [
                0.0,
                -zi,
                yg * zi + 4.0 * (A * n11 + B * n02),
                1.0 + yg * yg + 4.0 * n02,
                -xg * yg - 4.0 * n11,
                -xg,
            ],
            [
                -2.0 * (A * n20 + B * n11),
                0.0,
                2.0 * ((zi + A * xg) * n20 + B * xg * n11),
                2.0 * (yg * n20 + xg * n11),
                -4.0 * xg * n20,
                2.0 * n11,
            ],
            [
                -(A * n11 + B * n02),
                -(A * n20 + B * n11),
                A * yg * n20 + (3.0 * zi - C) * n11 + B * xg * n02,
                3.0 * yg * n11 + xg * n02,
                -(yg * n20 + 3.0 * xg * n11),
                n02 - n20,
            ],
            [
                0.0,
                -2.0 * (A * n11 + B * n02),
                2.0 * ((zi + B * yg) * n02 + A * yg * n11),
                4.0 * yg * n02,
                -2.0 * (yg * n11 + xg * n02),
                -2.0 * n11,
            ],
        ]
    )


def sphere_interaction_matrix(center_cam: np.ndarray, radius: float) -> np.ndarray:
    """Interaction matrix (5, 6) of the features of a sphere (centre in the camera frame, m;
    radius, m): exact, rank 3 (its null space is the rotations about the sphere's centre)."""
    return ellipse_interaction_matrix(
        project_sphere(center_cam, radius), *limb_plane(center_cam, radius)
    )


def sphere_center_from_features(features: np.ndarray, radius: float) -> np.ndarray:
    """The sphere centre (m, camera frame) whose image has these features, given its radius (m).

    This is the paper's depth from the apple's diameter made exact: the image's semi-minor axis
    b (normalised) satisfies b^2 = R^2 / (Z0^2 - R^2), so Z0 = R sqrt(1 + 1/b^2), which is the
    paper's Z = f d_A / w_p (w_p = 2 b f, in px) up to the factor sqrt(1 + b^2) (0.3 % at
    b = 0.08). The centroid then gives X0 = xg s2 / Z0 and Y0 = yg s2 / Z0 with s2 = Z0^2 - R^2.
    Uses only the minor axis, the one perspective does not stretch.
    """
    xg, yg, n20, n11, n02 = (float(v) for v in features)
    trace, det = n20 + n02, n20 * n02 - n11 * n11
    smaller = 0.5 * trace - np.sqrt(max(0.25 * trace * trace - det, 0.0))
    if not (np.isfinite(smaller) and smaller > 0.0 and radius > 0.0):
        raise ValueError(f"features {features} do not describe an ellipse of positive size")
    b2 = 4.0 * smaller
    z0 = radius * np.sqrt(1.0 + 1.0 / b2)
    s2 = z0 * z0 - radius * radius
    return np.array([xg * s2 / z0, yg * s2 / z0, z0])


def depth_from_diameter_m(focal_px: float, diameter_m: float, diameter_px: float) -> float:
    """The paper's depth estimate Z = f_px d_A / w_p (m), with the sign slip corrected."""
    if not (diameter_px > 0.0 and focal_px > 0.0 and diameter_m > 0.0):
        raise ValueError("focal length, apple diameter and observed diameter must be positive")
    return focal_px * diameter_m / diameter_px
