"""The simulated Asus Xtion: the colour stream of an eye-in-hand camera looking at the orchard.

It implements :class:`~server.hardware.protocols.CameraDriver` on a :class:`~server.clock.Clock`:
frames are captured at multiples of 1/fps, each showing the scene at its capture time (wind and
clouds from :class:`OrchardDynamics`) from the pose the arm has then, rendered and passed through
the sensor model (auto-gain, read noise, 8-bit). Like a real driver it hands out only the newest
frame; frames the reader was too slow for are skipped and counted as dropped. Each frame carries
the analytic ground truth of what it shows.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from server.clock import Clock
from server.engine.camera import CameraIntrinsics, XTION_640x480
from server.hardware.orchard.dynamics import OrchardDynamics
from server.hardware.orchard.render import OrchardRenderer
from server.hardware.orchard.scene import SceneSpec
from server.hardware.orchard.sensor import SensorModel
from server.hardware.orchard.truth import compute_truth
from server.hardware.protocols import Frame

CAPTURE_TIME_TOLERANCE_FRAMES = 1e-6
"""A capture time counts as reached when the clock is within this share of a frame period of it,
so that a clock advanced by n steps of 1/fps (with rounding) reaches frame n."""
SNAPSHOT_SEQ = -1
"""Sequence number of :meth:`SimulatedXtion.render_at` snapshots, which are not in the stream."""
SNAPSHOT_SETTLE_FRAMES = 6
"""Exposures a snapshot's fresh sensor takes of the same view first, so its auto-gain settles."""
SNAPSHOT_SETTLE_INTERVAL_TIME_CONSTANTS = 3.0
"""Spacing of those settling exposures, in auto-gain time constants."""


class SimulatedXtion:
    """A simulated Xtion PRO LIVE colour stream (640 x 480 at 30 Hz by default).

    ``pose_provider(t_s)`` gives T_base_cam (camera to base, m) at time t_s; the rig binds it to
    the arm's forward kinematics and the camera mount. The same scene, seed and sequence of read
    times and poses give bit-identical frames.
    """

    def __init__(
        self,
        scene: SceneSpec,
        clock: Clock,
        pose_provider: Callable[[float], np.ndarray],
        intrinsics: CameraIntrinsics = XTION_640x480,
        fps: float = 30.0,
        seed: int = 0,
    ) -> None:
        if not fps > 0.0:
            raise ValueError(f"fps must be positive, got {fps}")
        self.scene = scene
        self.intrinsics = intrinsics
        self.fps = float(fps)
        self.seed = seed
        self._clock = clock
        self._pose_provider = pose_provider
        self._dynamics = OrchardDynamics(scene)
        self._renderer = OrchardRenderer(scene, intrinsics)
        self._sensor = self._new_sensor()
        self._first_index = math.ceil(clock.now() * self.fps - CAPTURE_TIME_TOLERANCE_FRAMES)
        self._next_index = self._first_index
        self._frames_produced = 0
        self._frames_dropped = 0

    @property
    def frames_produced(self) -> int:
        """Frames returned by :meth:`read` so far."""
        return self._frames_produced

    @property
    def frames_dropped(self) -> int:
        """Frames whose capture time passed but which were skipped for a newer one."""
        return self._frames_dropped

    @property
    def dynamics(self) -> OrchardDynamics:
        """The wind and light model the frames are rendered with."""
        return self._dynamics

    def read(self) -> Frame | None:
        """The newest frame whose capture time the clock has reached and that was not returned
        yet, or None. Its ``seq`` counts capture slots since the camera started, so gaps in it
        show the drops. The first frame comes with a settled auto-gain, as from a real camera
        that was streaming before anyone looked."""
        newest_index = math.floor(self._clock.now() * self.fps + CAPTURE_TIME_TOLERANCE_FRAMES)
        if newest_index < self._next_index:
            return None
        self._frames_dropped += newest_index - self._next_index
        self._next_index = newest_index + 1
        stamp_s = newest_index / self.fps
        T_base_cam = np.array(self._pose_provider(stamp_s), dtype=float)
        settling = SNAPSHOT_SETTLE_FRAMES if self._frames_produced == 0 else 0
        frame = self._capture(
            stamp_s, T_base_cam, self._sensor, newest_index - self._first_index, settling
        )
        self._frames_produced += 1
        return frame

    def render_at(self, t_s: float, T_base_cam: np.ndarray) -> Frame:
        """A snapshot of the scene at t_s (s) from T_base_cam, outside the stream.

        It leaves the stream untouched (its auto-gain state and counters) and is a pure function
        of (scene, seed, t_s, pose): a fresh sensor exposes the same view a few times first, so
        the gain is the one the camera would settle to when looking at it.
        """
        T = np.array(T_base_cam, dtype=float)
        return self._capture(t_s, T, self._new_sensor(), SNAPSHOT_SEQ, SNAPSHOT_SETTLE_FRAMES)

    def _new_sensor(self) -> SensorModel:
        shape = (self.intrinsics.height_px, self.intrinsics.width_px)
        return SensorModel(self.scene.noise, shape=shape, seed=self.seed)

    def _capture(
        self,
        stamp_s: float,
        T_base_cam: np.ndarray,
        sensor: SensorModel,
        seq: int,
        settling_exposures: int = 0,
    ) -> Frame:
        """Pose the world at stamp_s, render it and expose it, after ``settling_exposures``
        earlier exposures of the same view that let the sensor's auto-gain adapt."""
        state = self._dynamics.state_at(stamp_s)
        radiance = self._renderer.render(state, T_base_cam).radiance
        interval_s = SNAPSHOT_SETTLE_INTERVAL_TIME_CONSTANTS * self.scene.noise.gain_time_constant_s
        for k in range(settling_exposures, 0, -1):
            sensor.apply(radiance, stamp_s - k * interval_s)
        return Frame(
            stamp_s=stamp_s,
            seq=seq,
            image_bgr=sensor.apply(radiance, stamp_s),
            truth=compute_truth(self.scene, state, T_base_cam, self.intrinsics),
        )
