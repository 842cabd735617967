"""The 3-D arm view: a viser server on a private loopback port, fed by a display thread.

The display thread (at most ``DISPLAY_HZ``) reads the latest snapshot and updates the Mico from
its official URDF with the live joint angles, the camera frustum, the apples at their estimated
positions (the target highlighted), the desired camera pose as a ghost frustum and the camera's
recent trajectory. It never runs in, or waits for, the control thread. The API serves viser's
page at /viser/ and relays its WebSocket, so one address serves everything.
"""

from __future__ import annotations

import threading
import time
from collections import deque

import numpy as np

from server.engine.camera import CameraIntrinsics
from server.engine.features import sphere_center_from_features
from server.engine.spatial import look_at_rotation, transform_points
from server.hardware.mico_description import load_display_model
from server.runtime.snapshot import Publisher

DISPLAY_HZ = 15.0
TRAIL_POINTS = 300
TARGET_RGB = (230, 40, 40)
CAMERA_RGB = (20, 120, 255)
GHOST_RGB = (230, 0, 0)
OTHER_RGB = (220, 180, 40)
MAX_CANDIDATES_SHOWN = 8


def _wxyz(rotation: np.ndarray) -> np.ndarray:
    """Quaternion (w, x, y, z) of a rotation matrix."""
    import viser.transforms as vtf

    return vtf.SO3.from_matrix(rotation).wxyz


class ArmView:
    """Owns the viser server and its display thread."""

    def __init__(
        self,
        publisher: Publisher,
        intrinsics: CameraIntrinsics,
        apple_radius_m: float = 0.038,
    ) -> None:
        import viser
        from viser.extras import ViserUrdf

        self._publisher = publisher
        self._intrinsics = intrinsics
        self._apple_radius_m = apple_radius_m
        fov_y_rad = float(np.radians(intrinsics.fov_deg[1]))
        aspect = intrinsics.width_px / intrinsics.height_px
        self.server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
        self.server.gui.configure_theme(show_share_button=False)
        self._urdf = ViserUrdf(self.server, load_display_model(), root_node_name="/mico")
        self._names = list(self._urdf.get_actuated_joint_names())
        scene = self.server.scene
        self._camera = scene.add_camera_frustum(
            "/camera", fov=fov_y_rad, aspect=aspect, scale=0.06, color=CAMERA_RGB
        )
        self._ghost = scene.add_camera_frustum(
            "/desired", fov=fov_y_rad, aspect=aspect, scale=0.06, color=GHOST_RGB, visible=False
        )
        self._apple = scene.add_icosphere(
            "/apple", radius=apple_radius_m, color=TARGET_RGB, visible=False
        )
        self._others = [
            scene.add_icosphere(
                f"/candidates/{i}",
                radius=apple_radius_m,
                color=OTHER_RGB,
                opacity=0.6,
                visible=False,
            )
            for i in range(MAX_CANDIDATES_SHOWN)
        ]
        self._trail_points: deque = deque(maxlen=TRAIL_POINTS)
        self._trail = None
        self._running = threading.Event()
        self._thread: threading.Thread | None = None
        self.updates = 0
        self._reported: set[str] = set()

    @property
    def port(self) -> int:
        """viser's own (loopback) port."""
        return self.server.get_port()

    def start(self) -> None:
        """Start the display thread."""
        self._running.set()
        self._thread = threading.Thread(target=self._run, name="view3d", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop the display thread and the viser server."""
        self._running.clear()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self.server.stop()

    def _run(self) -> None:
        last_seq = -1
        while self._running.is_set():
            started = time.monotonic()
            snapshot = self._publisher.latest()
            if snapshot is not None and snapshot.seq != last_seq:
                last_seq = snapshot.seq
                try:
                    self._update(snapshot)
                except Exception as error:  # the 3-D view must never take the engine down
                    self._report(snapshot.t_s, error)
            time.sleep(max(0.0, 1.0 / DISPLAY_HZ - (time.monotonic() - started)))

    def _report(self, t_s: float, error: Exception) -> None:
        """Log a display failure once per kind (the view goes on with the next snapshot)."""
        kind = type(error).__name__
        if kind not in self._reported:
            self._reported.add(kind)
            self._publisher.log(t_s, "WARNING", f"3-D view update failed: {error}", "", None)

    def _joint_vector(self, joints_rad: np.ndarray) -> np.ndarray:
        values = np.zeros(len(self._names))
        for i, name in enumerate(self._names):
            if name.startswith("m1n6s200_joint_") and name[-1].isdigit():
                index = int(name[-1]) - 1
                if 0 <= index < 6:
                    values[i] = joints_rad[index]
        return values

    def _update(self, snapshot) -> None:
        if not np.all(np.isfinite(snapshot.joints_rad)):
            return
        self._urdf.update_cfg(self._joint_vector(np.asarray(snapshot.joints_rad)))
        T = np.asarray(snapshot.T_base_cam)
        self._camera.position = T[:3, 3]
        self._camera.wxyz = _wxyz(T[:3, :3])
        self._trail_points.append(T[:3, 3].copy())
        if len(self._trail_points) >= 2 and self.updates % 5 == 0:
            points = np.array(self._trail_points)
            segments = np.stack([points[:-1], points[1:]], axis=1)
            if self._trail is None:
                self._trail = self.server.scene.add_line_segments(
                    "/trail", segments, colors=CAMERA_RGB, thickness=2, thickness_units="screen"
                )
            else:
                self._trail.points = segments
        apple = snapshot.apple_center_base_m
        goal = snapshot.goal_position_base_m
        self._apple.visible = apple is not None
        if apple is not None:
            self._apple.position = np.asarray(apple)
        self._ghost.visible = apple is not None and goal is not None
        if apple is not None and goal is not None:
            self._ghost.position = np.asarray(goal)
            self._ghost.wxyz = _wxyz(
                look_at_rotation(np.asarray(apple) - np.asarray(goal), -T[:3, 1])
            )
        self._show_candidates(snapshot, T)
        self.updates += 1

    def _show_candidates(self, snapshot, T_base_cam: np.ndarray) -> None:
        """The other apples: each candidate circle placed in 3-D by the depth its image size
        gives for an apple of the configured radius (the paper's depth from the diameter)."""
        shown = 0
        for candidate in snapshot.candidates[:MAX_CANDIDATES_SHOWN]:
            features = np.concatenate(
                [
                    self._intrinsics.to_normalised(np.array([candidate.x_px, candidate.y_px])),
                    self._intrinsics.moments_to_normalised(
                        candidate.r_px**2 / 4, 0.0, candidate.r_px**2 / 4
                    ),
                ]
            )
            centre = transform_points(
                T_base_cam, sphere_center_from_features(features, self._apple_radius_m)
            )
            target = snapshot.apple_center_base_m
            if target is not None and np.linalg.norm(centre - np.asarray(target)) < 0.03:
                continue
            handle = self._others[shown]
            handle.position = centre
            handle.visible = True
            shown += 1
        for handle in self._others[shown:]:
            handle.visible = False
