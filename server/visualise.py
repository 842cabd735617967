"""Pictures for people: ground-truth and feature overlays drawn on camera frames (OpenCV)."""

from __future__ import annotations

import cv2
import numpy as np

from server.engine.features import Ellipse

GREEN_BGR = (40, 220, 40)
RED_BGR = (40, 40, 235)
YELLOW_BGR = (0, 215, 255)
_SUBPIXEL_SHIFT = 4


def draw_ellipse(
    image_bgr: np.ndarray, ellipse: Ellipse, colour_bgr: tuple[int, int, int], thickness: int = 2
) -> None:
    """Draw an ellipse given in pixels, with sub-pixel precision, in place."""
    scale = 1 << _SUBPIXEL_SHIFT
    cv2.ellipse(
        image_bgr,
        (round(ellipse.xc * scale), round(ellipse.yc * scale)),
        (round(ellipse.semi_major * scale), round(ellipse.semi_minor * scale)),
        float(np.degrees(ellipse.angle_rad)),
        0.0,
        360.0,
        colour_bgr,
        thickness,
        cv2.LINE_AA,
        _SUBPIXEL_SHIFT,
    )


def draw_label(image_bgr: np.ndarray, text: str, x_px: float, y_px: float, colour) -> None:
    """Draw a short text with a dark outline so it reads on any background, in place."""
    origin = (int(x_px), int(y_px))
    font = cv2.FONT_HERSHEY_SIMPLEX
    cv2.putText(image_bgr, text, origin, font, 0.45, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(image_bgr, text, origin, font, 0.45, colour, 1, cv2.LINE_AA)


def draw_truth(image_bgr: np.ndarray, truth, target_id: int) -> np.ndarray:
    """A copy of the frame with every apple's true ellipse: the target in green, others yellow,
    each labelled with its id and the visible fraction of its boundary."""
    out = image_bgr.copy()
    for apple in truth.apples:
        if apple.ellipse_px is None:
            continue
        colour = GREEN_BGR if apple.apple_id == target_id else YELLOW_BGR
        draw_ellipse(out, apple.ellipse_px, colour)
        label = f"{apple.apple_id} vis {apple.visible_fraction:.2f}"
        draw_label(out, label, apple.ellipse_px.xc - 30, apple.ellipse_px.yc - 4, colour)
    return out
