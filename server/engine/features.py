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
