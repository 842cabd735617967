"""Kinematics of the Kinova Mico (m1n6s200) with pinocchio, and the eye-in-hand camera frame.

The driver reports six arm joint angles (rad); pinocchio's configuration has nq = 14 entries
(continuous joints are (cos, sin) pairs, the two-finger gripper adds four joints). This module maps
between the two, and gives poses ``T_base_<frame>`` (4x4, m) and Jacobians of twists expressed in
the base frame ``m1n6s200_link_base``.

A :class:`MicoKinematics` owns a pinocchio ``Data`` scratch buffer: use one instance per thread
(:meth:`MicoKinematics.clone` shares the immutable model).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from server.engine.spatial import make_transform, rotation_from_rpy

ARM_JOINT_NAMES: tuple[str, ...] = tuple(f"m1n6s200_joint_{i}" for i in range(1, 7))
BASE_FRAME = "m1n6s200_link_base"
END_EFFECTOR_FRAME = "m1n6s200_end_effector"

HOME_JOINTS_RAD = np.array([4.80469, 2.92482, 1.002, 4.20319, 1.4458, 1.3233])
"""The MoveIt "Home" configuration of the Mico (rad)."""


def default_T_ee_cam() -> np.ndarray:
    """A plausible Xtion mount on the Mico's hand, T_ee_cam (m).

    The end-effector frame's Z axis is the tool's approach axis; the camera's optical axis (its Z)
    is kept parallel to it, and the sensor sits 7 cm off the approach axis along the hand's -X
    (above the fingers) and 2 cm behind the tool point, so that the gripper is out of view.
    """
    return make_transform(rotation_from_rpy(0.0, 0.0, 0.0), np.array([-0.07, 0.0, -0.02]))


@dataclass(frozen=True)
class JointLimits:
    """Limits read from the URDF, for the six arm joints."""

    lower_rad: np.ndarray
    upper_rad: np.ndarray
    velocity_rad_s: np.ndarray
    continuous: np.ndarray


class MicoKinematics:
    """Forward kinematics and Jacobians of the Mico's end effector and eye-in-hand camera."""

    def __init__(
        self,
        urdf_xml: str,
        T_ee_cam: np.ndarray | None = None,
        *,
        _model: pin.Model | None = None,
    ) -> None:
        self.model: pin.Model = _model if _model is not None else pin.buildModelFromXML(urdf_xml)
        self._urdf_xml = urdf_xml
        self.data = self.model.createData()
        self.T_ee_cam = np.array(default_T_ee_cam() if T_ee_cam is None else T_ee_cam, dtype=float)
        self.ee_frame_id = self.model.getFrameId(END_EFFECTOR_FRAME)
        self._joint_ids = [self.model.getJointId(name) for name in ARM_JOINT_NAMES]
        joints = [self.model.joints[i] for i in self._joint_ids]
        self._idx_q = np.array([j.idx_q for j in joints])
        self._idx_v = np.array([j.idx_v for j in joints])
        self._continuous = np.array([j.nq == 2 for j in joints])
        self.limits = self._read_limits()

    def clone(self) -> MicoKinematics:
        """A new instance sharing the (immutable) model, with its own scratch data."""
        return MicoKinematics(self._urdf_xml, self.T_ee_cam, _model=self.model)

    def _read_limits(self) -> JointLimits:
        lower = np.full(6, -np.inf)
        upper = np.full(6, np.inf)
        for k, (iq, cont) in enumerate(zip(self._idx_q, self._continuous, strict=True)):
            if not cont:
                lower[k] = self.model.lowerPositionLimit[iq]
                upper[k] = self.model.upperPositionLimit[iq]
        velocity = np.array([self.model.velocityLimit[iv] for iv in self._idx_v])
        return JointLimits(lower, upper, velocity, self._continuous.copy())

    def configuration(self, joints_rad: np.ndarray) -> np.ndarray:
        """Pinocchio configuration (nq) for six arm joint angles (rad); fingers open."""
        q = pin.neutral(self.model)
        for angle, iq, cont in zip(joints_rad, self._idx_q, self._continuous, strict=True):
            if cont:
                q[iq], q[iq + 1] = np.cos(angle), np.sin(angle)
            else:
                q[iq] = angle
        return q

    def joint_angles(self, q: np.ndarray) -> np.ndarray:
        """Six arm joint angles (rad) from a pinocchio configuration (continuous in (-pi, pi])."""
        angles = np.empty(6)
        for k, (iq, cont) in enumerate(zip(self._idx_q, self._continuous, strict=True)):
            angles[k] = np.arctan2(q[iq + 1], q[iq]) if cont else q[iq]
        return angles

    def frame_pose(self, joints_rad: np.ndarray, frame_name: str) -> np.ndarray:
        """T_base_frame (4x4) of any URDF frame."""
        frame_id = self.model.getFrameId(frame_name)
        if frame_id >= len(self.model.frames):
            raise KeyError(f"no frame {frame_name!r} in the Mico model")
        pin.framesForwardKinematics(self.model, self.data, self.configuration(joints_rad))
        return self.data.oMf[frame_id].homogeneous.copy()

    def ee_pose(self, joints_rad: np.ndarray) -> np.ndarray:
        """T_base_ee (4x4): the tool pose the driver reports."""
        return self.frame_pose(joints_rad, END_EFFECTOR_FRAME)

    def camera_pose(self, joints_rad: np.ndarray) -> np.ndarray:
        """T_base_cam (4x4) = T_base_ee @ T_ee_cam."""
        return self.ee_pose(joints_rad) @ self.T_ee_cam

    def link_poses(self, joints_rad: np.ndarray) -> dict[str, np.ndarray]:
        """T_base_link for every link frame (for display)."""
        pin.framesForwardKinematics(self.model, self.data, self.configuration(joints_rad))
        return {
            frame.name: self.data.oMf[i].homogeneous.copy()
            for i, frame in enumerate(self.model.frames)
            if frame.type == pin.FrameType.BODY
        }

    def ee_jacobian(self, joints_rad: np.ndarray) -> np.ndarray:
        """6x6 Jacobian: joint rates (rad/s) to the end effector's twist in base axes.

        The linear rows give the velocity (m/s) of the end-effector origin, the angular rows its
        angular velocity (rad/s), both expressed in the base frame (what ``in/cartesian_velocity``
        takes).
        """
        q = self.configuration(joints_rad)
        J = pin.computeFrameJacobian(
            self.model, self.data, q, self.ee_frame_id, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        )
        return J[:, self._idx_v].copy()

    def camera_jacobian(self, joints_rad: np.ndarray) -> np.ndarray:
        """6x6 Jacobian: joint rates (rad/s) to the camera's twist in camera axes (v_cam)."""
        q = self.configuration(joints_rad)
        pin.framesForwardKinematics(self.model, self.data, q)
        J_ee_local = pin.computeFrameJacobian(
            self.model, self.data, q, self.ee_frame_id, pin.ReferenceFrame.LOCAL
        )[:, self._idx_v]
        ee_to_cam = pin.SE3(self.T_ee_cam[:3, :3], self.T_ee_cam[:3, 3]).inverse()
        return ee_to_cam.toActionMatrix() @ J_ee_local

    def wrap(self, joints_rad: np.ndarray) -> np.ndarray:
        """Wrap continuous joints into (-pi, pi]; bounded joints are left as they are."""
        out = np.array(joints_rad, dtype=float)
        out[self._continuous] = np.angle(np.exp(1j * out[self._continuous]))
        return out
