"""Pinhole camera model: intrinsics and conversions between pixels and normalised coordinates.

Normalised coordinates are x = (u - cx) / fx, y = (v - cy) / fy; the camera frame has X right,
Y down and Z forward along the optical axis (OpenCV convention).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics of an undistorted camera (all in px)."""

    width_px: int = 640
    height_px: int = 480
    fx_px: float = 570.34
    fy_px: float = 570.34
    cx_px: float = 319.5
    cy_px: float = 239.5

    def __post_init__(self) -> None:
        values = (self.fx_px, self.fy_px, self.cx_px, self.cy_px)
        if not all(np.isfinite(v) for v in values):
            raise ValueError(f"camera intrinsics must be finite, got {values}")
        if self.fx_px <= 0 or self.fy_px <= 0:
            raise ValueError("focal lengths fx_px and fy_px must be positive")
        if self.width_px <= 0 or self.height_px <= 0:
            raise ValueError("image size must be positive")

    @property
    def matrix(self) -> np.ndarray:
        """The 3x3 matrix K mapping normalised homogeneous points to pixels."""
        return np.array(
            [[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0.0, 0.0, 1.0]]
        )

    @property
    def fov_deg(self) -> tuple[float, float]:
        """Horizontal and vertical field of view (deg)."""
        h = 2.0 * np.degrees(np.arctan(self.width_px / (2.0 * self.fx_px)))
        v = 2.0 * np.degrees(np.arctan(self.height_px / (2.0 * self.fy_px)))
        return float(h), float(v)

    def to_normalised(self, uv_px: np.ndarray) -> np.ndarray:
        """Pixels (..., 2) to normalised image coordinates (..., 2)."""
        uv = np.asarray(uv_px, dtype=float)
        return np.stack(
            [(uv[..., 0] - self.cx_px) / self.fx_px, (uv[..., 1] - self.cy_px) / self.fy_px],
            axis=-1,
        )

    def to_pixels(self, xy: np.ndarray) -> np.ndarray:
        """Normalised image coordinates (..., 2) to pixels (..., 2)."""
        xy = np.asarray(xy, dtype=float)
        return np.stack(
            [xy[..., 0] * self.fx_px + self.cx_px, xy[..., 1] * self.fy_px + self.cy_px], axis=-1
        )

    def project(self, points_cam_m: np.ndarray) -> np.ndarray:
        """Project camera-frame points (..., 3) in m to pixels (..., 2); Z must be positive."""
        p = np.asarray(points_cam_m, dtype=float)
        return self.to_pixels(p[..., :2] / p[..., 2:3])

    def pixel_rays(self) -> np.ndarray:
        """Unnormalised ray directions (H, W, 3) through every pixel centre, with Z = 1."""
        u = np.arange(self.width_px, dtype=np.float64)
        v = np.arange(self.height_px, dtype=np.float64)
        uu, vv = np.meshgrid(u, v)
        return np.stack(
            [(uu - self.cx_px) / self.fx_px, (vv - self.cy_px) / self.fy_px, np.ones_like(uu)],
            axis=-1,
        )

    def moments_to_normalised(self, n20_px: float, n11_px: float, n02_px: float) -> np.ndarray:
        """Centred second-order moments (normalised by area) from px^2 to normalised units."""
        return np.array(
            [
                n20_px / self.fx_px**2,
                n11_px / (self.fx_px * self.fy_px),
                n02_px / self.fy_px**2,
            ]
        )

    def moments_to_pixels(self, n20: float, n11: float, n02: float) -> np.ndarray:
        """Centred second-order moments from normalised units to px^2."""
        return np.array([n20 * self.fx_px**2, n11 * self.fx_px * self.fy_px, n02 * self.fy_px**2])


XTION_640x480 = CameraIntrinsics()
