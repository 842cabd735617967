"""The two driver protocols that the loop talks to, and the records they exchange.

Both the simulated twins (``sim_arm``, ``sim_camera``) and the real drivers (kinova-ros over
rosbridge, OpenCV or ROS cameras) implement them, so the loop cannot tell which it drives.
Every record carries the time (s, on the driver's clock) at which it was measured, because real
state arrives asynchronously (the Mico publishes joint state at 10 Hz over the network).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np


@dataclass(frozen=True)
class ArmState:
    """What the arm reports: joint angles (rad, as ``out/joint_state``) and the tool pose."""

    stamp_s: float
    joints_rad: np.ndarray
    joint_velocities_rad_s: np.ndarray
    T_base_ee: np.ndarray
    connected: bool = True
    moving: bool = False
    faults: tuple[str, ...] = ()


@dataclass(frozen=True)
class Frame:
    """One colour image from the camera: uint8 BGR (H, W, 3) with its capture time and number.

    ``truth`` is filled by simulated cameras only (ground truth of the rendered scene).
    """

    stamp_s: float
    seq: int
    image_bgr: np.ndarray
    truth: Any = field(default=None, compare=False)


class ArmDriver(Protocol):
    """An arm that takes streamed velocity commands and reports its state.

    Commands must be streamed at 100 Hz: the arm stops when they stop (the Kinova DSP behaviour).
    """

    def send_cartesian_velocity(self, linear_m_s: np.ndarray, angular_rad_s: np.ndarray) -> None:
        """Tool twist in the base frame: linear (m/s) and angular (rad/s)."""
        ...

    def send_joint_velocity(self, joint_deg_s: np.ndarray) -> None:
        """Six joint rates in deg/s (as kinova-ros ``in/joint_velocity``)."""
        ...

    def stop(self) -> None:
        """Stop now: discard the current command; the arm decelerates to rest."""
        ...

    def read_state(self) -> ArmState:
        """The latest state the arm reported."""
        ...


class CameraDriver(Protocol):
    """A camera yielding timestamped, sequence-numbered colour frames."""

    def read(self) -> Frame | None:
        """The newest frame not yet returned, or None when there is none yet."""
        ...
