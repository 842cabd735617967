"""The paper's figure for a recorded run: the initial image with the observed (green) and
desired (red) ellipses, the converged image, and the feature error and the camera velocity
over time (``orchard-servo report RUN_DIR``)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from server.engine.features import ellipse_from_features

GREEN_BGR = (0, 200, 0)
RED_BGR = (0, 0, 230)
ERROR_LABELS = ("x_g", "y_g", "n20", "n11", "n02")
VELOCITY_LABELS = ("vx", "vy", "vz", "wx", "wy", "wz")


def draw_ellipse(image_bgr: np.ndarray, features_px, colour: tuple[int, int, int]) -> None:
    """Draw the ellipse of (x0, y0, n20, n11, n02) px features on the image, in place."""
    if features_px is None:
        return
    e = ellipse_from_features(np.asarray(features_px))
    cv2.ellipse(
        image_bgr,
        (round(e.xc), round(e.yc)),
        (round(e.semi_major), round(e.semi_minor)),
        float(np.degrees(e.angle_rad)),
        0,
        360,
        colour,
        2,
        cv2.LINE_AA,
    )


def load_record(directory: Path) -> tuple[dict, dict, list[dict]]:
    """summary, series and key-frame index of a recorded run; a clear error if incomplete."""
    missing = [
        name
        for name in ("summary.json", "series.json", "frames.json")
        if not (directory / name).is_file()
    ]
    if missing:
        raise FileNotFoundError(f"{directory} is not a run record (missing {', '.join(missing)})")
    summary = json.loads((directory / "summary.json").read_text())
    series = json.loads((directory / "series.json").read_text())["series"]
    frames = json.loads((directory / "frames.json").read_text())
    return summary, series, frames


def _annotated(directory: Path, frame: dict) -> np.ndarray:
    image = cv2.imread(str(directory / frame["file"]))
    if image is None:
        raise FileNotFoundError(f"cannot read {directory / frame['file']}")
    draw_ellipse(image, frame["desired_px"], RED_BGR)
    draw_ellipse(image, frame["observed_px"], GREEN_BGR)
    return image[:, :, ::-1]


def draw_report(directory: Path, out: Path | None = None) -> Path:
    """Draw the run's figure to ``out`` (default RUN_DIR/figure.png) and return its path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    summary, series, frames = load_record(directory)
    by_label = {frame["label"]: frame for frame in frames}
    last = by_label.get("converged") or by_label.get("final")
    t = np.asarray(series["t_s"])
    errors = np.array([e if e is not None else [np.nan] * 5 for e in series["error"]])
    velocities = np.asarray(series["v_cam"])
    figure = plt.figure(figsize=(11, 8), constrained_layout=True)
    grid = figure.add_gridspec(3, 2, height_ratios=[1.4, 1, 1])
    for column, (frame, title) in enumerate(
        [(by_label.get("initial"), "initial"), (last, last["label"] if last else "final")]
    ):
        axis = figure.add_subplot(grid[0, column])
        axis.set_axis_off()
        if frame is not None:
            axis.imshow(_annotated(directory, frame))
            axis.set_title(f"{title} (t = {frame['t_s']:.2f} s): observed green, desired red")
    error_axis = figure.add_subplot(grid[1, :])
    for i, label in enumerate(ERROR_LABELS):
        error_axis.plot(t, errors[:, i], label=label, linewidth=1)
    norm = [np.nan if e is None else e for e in series["error_norm"]]
    error_axis.plot(t, norm, "k--", label="sum of squares", linewidth=1)
    error_axis.set_ylabel("feature error (normalised)")
    error_axis.legend(ncol=6, fontsize=8)
    error_axis.grid(alpha=0.3)
    velocity_axis = figure.add_subplot(grid[2, :], sharex=error_axis)
    for i, label in enumerate(VELOCITY_LABELS):
        velocity_axis.plot(t, velocities[:, i], label=label, linewidth=1)
    velocity_axis.set_ylabel("camera velocity (m/s, rad/s)")
    velocity_axis.set_xlabel("time (s)")
    velocity_axis.legend(ncol=6, fontsize=8)
    velocity_axis.grid(alpha=0.3)
    converged = summary.get("time_to_converge_s")
    for axis in (error_axis, velocity_axis):
        if converged is not None:
            axis.axvline(converged, color="grey", linestyle=":")
    title = f"{summary.get('scenario', 'run')} (seed {summary.get('seed', '-')}): "
    title += str(summary.get("state", ""))
    if summary.get("final_position_error_mm") is not None:
        title += f", final position error {summary['final_position_error_mm']:.1f} mm"
    figure.suptitle(title)
    out = out or directory / "figure.png"
    figure.savefig(out, dpi=90)
    plt.close(figure)
    return out
