"""The simulated Asus Xtion colour sensor: auto-gain, 8-bit saturation and read noise.

The renderer produces linear radiance (about [0, 1.5], 1 ~ a white surface in full sun); the sensor
maps it to digital numbers DN = 255 * gain * radiance + noise and saturates to uint8, like the
camera's auto-exposure followed by its ADC. With auto-gain off the exposure is fixed at gain 1.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from server.hardware.orchard.scene import CameraNoiseSpec

DN_PER_UNIT_RADIANCE = 255.0
NOISE_MARGIN_PX = 64
DARKEST_MEASURABLE_MEAN_DN = 0.5


class SensorModel:
    """Stateful sensor: the gain adapts from frame to frame, noise comes from a seeded field.

    Drawing fresh Gaussian noise for 640x480x3 values every frame is the costliest part of a naive
    sensor, so one noise image a margin larger than the frame is drawn once; each frame adds a
    window of it at a random offset and with a random sign (65 x 65 x 2 variants; two windows at
    different offsets are independent pixel by pixel). Offsets and signs come from the sensor's
    own seeded RNG (never OpenCV's global one), so the output is a pure function of the seed and
    the (radiance, t) sequence.
    """

    def __init__(self, noise: CameraNoiseSpec, shape: tuple[int, int], seed: int) -> None:
        self.noise = noise
        self.height_px, self.width_px = shape
        self._rng = np.random.default_rng(seed)
        self._noise_field = self._draw_noise_field() if noise.read_noise_dn > 0.0 else None
        self._gain = 1.0
        self._last_t_s: float | None = None

    @property
    def gain(self) -> float:
        """The gain applied to the next frame (1 = fixed exposure)."""
        return self._gain

    def apply(self, radiance: np.ndarray, t_s: float) -> np.ndarray:
        """Expose, add read noise and quantise one frame of radiance (H, W, 3) taken at t_s (s).

        The frame is exposed with the current gain; its mean level (DN) then drives the gain for
        the next frame, as a camera's auto-exposure reacts to what it has just measured.
        """
        if radiance.shape[:2] != (self.height_px, self.width_px):
            raise ValueError(
                f"radiance has shape {radiance.shape}, sensor expects "
                f"{(self.height_px, self.width_px)}"
            )
        radiance = np.asarray(radiance, dtype=np.float32)
        scale = DN_PER_UNIT_RADIANCE * self._gain
        if self._noise_field is None:
            image = cv2.convertScaleAbs(radiance, alpha=scale)
        else:
            window, sign = self._noise_window()
            image = cv2.addWeighted(radiance, scale, window, sign, 0.0, dtype=cv2.CV_8U)
        if self.noise.auto_gain:
            self._update_gain(image, t_s)
        self._last_t_s = t_s
        return image

    def _draw_noise_field(self) -> np.ndarray:
        """Gaussian noise (DN) of std read_noise_dn, NOISE_MARGIN_PX larger than the frame."""
        shape = (self.height_px + NOISE_MARGIN_PX, self.width_px + NOISE_MARGIN_PX, 3)
        field = self._rng.standard_normal(shape, dtype=np.float32)
        field *= np.float32(self.noise.read_noise_dn)
        return field

    def _noise_window(self) -> tuple[np.ndarray, float]:
        """A frame-sized window of the noise field (a view, no copy) and the sign to add it with."""
        dy, dx = (int(v) for v in self._rng.integers(NOISE_MARGIN_PX + 1, size=2))
        sign = 1.0 if self._rng.integers(2) else -1.0
        return self._noise_field[dy : dy + self.height_px, dx : dx + self.width_px], sign

    def _update_gain(self, image: np.ndarray, t_s: float) -> None:
        """First-order lag of log(gain) towards the gain that would hit the target mean level.

        Working on the measured (saturated) output makes the loop settle where the image's mean
        really equals the target, even when highlights clip.
        """
        if self._last_t_s is None:
            return
        dt_s = max(t_s - self._last_t_s, 0.0)
        tau_s = self.noise.gain_time_constant_s
        blend = 1.0 if tau_s <= 0.0 else 1.0 - math.exp(-dt_s / tau_s)
        b, g, r, _ = cv2.mean(image)
        mean_dn = max((b + g + r) / 3.0, DARKEST_MEASURABLE_MEAN_DN)
        log_gain = math.log(self._gain) + blend * math.log(self.noise.target_mean_dn / mean_dn)
        self._gain = min(max(math.exp(log_gain), self.noise.min_gain), self.noise.max_gain)
