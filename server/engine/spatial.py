"""Rigid transforms and twists as plain numpy arrays.

A transform ``T_a_b`` (4x4) maps points expressed in frame b to frame a: p_a = T_a_b @ p_b.
A twist is ordered (vx, vy, vz, wx, wy, wz): linear m/s then angular rad/s.
"""

from __future__ import annotations

import numpy as np


def make_transform(rotation: np.ndarray, translation_m: np.ndarray) -> np.ndarray:
    """Build a 4x4 homogeneous transform from a 3x3 rotation and a translation (m)."""
    T = np.eye(4)
    T[:3, :3] = rotation
    T[:3, 3] = translation_m
    return T


def invert_transform(T_a_b: np.ndarray) -> np.ndarray:
    """Return T_b_a, the inverse of a rigid transform, without a general matrix inverse."""
    R = T_a_b[:3, :3]
    t = T_a_b[:3, 3]
    return make_transform(R.T, -R.T @ t)


def transform_points(T_a_b: np.ndarray, points_b: np.ndarray) -> np.ndarray:
    """Apply T_a_b to points (..., 3) expressed in frame b."""
    p = np.asarray(points_b, dtype=float)
    return p @ T_a_b[:3, :3].T + T_a_b[:3, 3]


def skew(v: np.ndarray) -> np.ndarray:
    """The 3x3 skew-symmetric matrix S(v) with S(v) @ u = v x u."""
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def rotation_from_axis_angle(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """Rodrigues' formula: rotation of angle_rad (rad) about a unit axis."""
    axis = np.asarray(axis, dtype=float)
    norm = np.linalg.norm(axis)
    if norm < 1e-12 or abs(angle_rad) < 1e-15:
        return np.eye(3)
    K = skew(axis / norm)
    return np.eye(3) + np.sin(angle_rad) * K + (1.0 - np.cos(angle_rad)) * (K @ K)


def rotation_from_rpy(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """URDF convention: R = Rz(yaw) @ Ry(pitch) @ Rx(roll)."""
    cr, sr = np.cos(roll_rad), np.sin(roll_rad)
    cp, sp = np.cos(pitch_rad), np.sin(pitch_rad)
    cy, sy = np.cos(yaw_rad), np.sin(yaw_rad)
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def rotation_angle_rad(R: np.ndarray) -> float:
    """Angle (rad) of a rotation matrix, robust near 0 and pi."""
    cos_angle = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.arccos(cos_angle))


def look_at_rotation(forward: np.ndarray, up_hint: np.ndarray) -> np.ndarray:
    """Rotation whose Z axis points along ``forward`` and whose -Y axis is as close as possible
    to ``up_hint`` (camera convention: X right, Y down, Z forward)."""
    z = np.asarray(forward, dtype=float)
    z = z / np.linalg.norm(z)
    up = np.asarray(up_hint, dtype=float)
    x = np.cross(-up, z)
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0, 1.0, 0]), z)
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    return np.column_stack([x, y, z])


def twist_transform(T_a_b: np.ndarray) -> np.ndarray:
    """The 6x6 matrix mapping a twist expressed in frame b to frame a (the paper's eq. 1):

    [[R, S(t) R], [0, R]] with R, t the rotation and translation of T_a_b.
    """
    R = T_a_b[:3, :3]
    t = T_a_b[:3, 3]
    W = np.zeros((6, 6))
    W[:3, :3] = R
    W[:3, 3:] = skew(t) @ R
    W[3:, 3:] = R
    return W


def exp_twist(twist: np.ndarray, dt_s: float) -> np.ndarray:
    """Rigid motion exp(twist * dt) in SE(3) for a body twist (v m/s, w rad/s) held for dt_s."""
    v = np.asarray(twist[:3], dtype=float) * dt_s
    w = np.asarray(twist[3:], dtype=float) * dt_s
    theta = np.linalg.norm(w)
    R = rotation_from_axis_angle(w, theta)
    if theta < 1e-12:
        V = np.eye(3)
    else:
        K = skew(w / theta)
        V = np.eye(3) + (1 - np.cos(theta)) / theta * K + (theta - np.sin(theta)) / theta * (K @ K)
    return make_transform(R, V @ v)


def rotation_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector (axis * angle, rad) of a rotation matrix; inverse of Rodrigues' formula."""
    angle = rotation_angle_rad(R)
    if angle < 1e-9:
        return np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2.0
    if np.pi - angle < 1e-6:
        axis = np.sqrt(np.clip((np.diag(R) + 1.0) / 2.0, 0.0, None))
        signs = np.sign(np.array([1.0, R[0, 1] + R[1, 0], R[0, 2] + R[2, 0]]))
        axis = axis * np.where(signs == 0, 1.0, signs)
        return axis / np.linalg.norm(axis) * angle
    vee = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return vee * angle / (2.0 * np.sin(angle))


def interpolate_pose(T_a: np.ndarray, T_b: np.ndarray, s: float) -> np.ndarray:
    """The pose a fraction s in [0, 1] of the way from T_a to T_b: translation linearly, rotation
    along the geodesic (slerp)."""
    R_ab = T_a[:3, :3].T @ T_b[:3, :3]
    log = rotation_log(R_ab)
    R = T_a[:3, :3] @ rotation_from_axis_angle(log, s * np.linalg.norm(log))
    return make_transform(R, (1.0 - s) * T_a[:3, 3] + s * T_b[:3, 3])
