"""The paper's feature tracker: select the target apple, then follow its outline frame by frame.

States (each transition carries a reason):

- SEARCHING: no target yet; every frame the adaptive Hough detector searches the whole image and
  the decision matrix D accumulates its candidates. The first cycle moves to SELECTING.
- SELECTING: D grows until max D > T (2 to 5 cycles); the target is then the candidate at D's
  peak. If the operator must confirm, the tracker waits (still updating D) until confirmed.
- TRACKING: a circular ROI around the predicted target is the search space. Inside it the apple's
  colour membership is thresholded, its boundaries are traced as OpenCV contours without
  approximation (the Freeman chain code), the contour that belongs to the target is kept and an
  ellipse is fitted to it with RANSAC (leaf edges, holes and specular blobs are outliers); its
  inliers are moved onto the membership's steepest fall, then onto the colour edge there
  (`refine_to_edges`, `refine_to_colour_edges`) and the ellipse refitted. The
  fit must stay consistent with the prediction (position and size), so that the tracker never
  silently switches to a neighbouring apple.
- LOST: the target was not found in the ROI; the ROI grows step by step around the last known
  position; once it covers the whole image D is reset at the last known position and the
  tracker searches again.

Everything here is pure computation: frames and their time (s) come in as arguments.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from server.engine.camera import CameraIntrinsics
from server.engine.decision import DecisionConfig, DecisionMatrix, Expectation, Selection
from server.engine.detector import (
    FRUIT_CHROMA_LAB,
    FRUIT_CHROMA_SOFTNESS_LAB,
    LAB_UNITS_OF_LAB_U8,
    OPENING_KERNEL,
    WARM_HUE_AXIS_DEG,
    Candidate,
    DetectorConfig,
    detect_candidates,
    lab_planes_of_u8,
    logistic,
)
from server.engine.ellipse_fit import (
    EllipseFit,
    RansacConfig,
    ransac_ellipse,
    refine_to_colour_edges,
    refine_to_edges,
)
from server.engine.features import Ellipse

BLACK_FRAME_MEAN_DN = 4.0
FRAME_CHECK_ROW_STRIDE = 4
"""The black / saturated frame test averages every 4th row: a quarter of the frame estimates
its mean to well under a DN, and cv2.mean reads whole rows in 0.02 ms where NumPy's mean of
every 4th pixel of every 4th row (a strided view) took 0.11 ms on a 640 x 480 frame."""
MIN_CHROMA_FOR_HUE = 8.0
"""Lab chroma below which a pixel's hue is not trusted (glare, deep shade, grey)."""
STATISTICS_STEP_PX = 2
"""Colour statistics (the membership threshold's medians, the skin model) use every second
pixel in each direction: a quarter of the work, the same medians to well within their spread."""
SURROUNDINGS_RING = (1.25, 1.6)
"""Inner and outer radius (multiples of the predicted radius) of the ring whose membership is
the apple's surroundings for the membership threshold."""
SURROUNDINGS_STEP_PX = 4
"""The membership threshold's surroundings (SURROUNDINGS_RING, most of the ROI's area) are
sampled every 4th pixel in each direction: over 2 000 samples for a large apple, about 180
for one of 30 px radius, each median well within its spread."""
BAND_CROP_MARGIN_PX = 12.0
"""Margin (px) of the crop beyond the outer edge of the band: the membership blur's reach
(3 sigma), the edge refinements' search along the normals (4 px) and the colour-edge window's
margin (COLOUR_EDGE_SEARCH_PX + COLOUR_EDGE_MARGIN_PX)."""
SKIN_LEARNING_RATE = 0.2
"""Share of each frame's skin colour in the running average."""


SATURATED_FRAME_MEAN_DN = 250.0
COLOUR_EDGE_BLUR_PX = 1.0
COLOUR_EDGE_KERNEL_PX = 5
"""Gaussian blur (sigma px, kernel px) of the ROI's Lab planes before the colour edges are
located: sensor noise would otherwise make single-pixel differences the strongest."""
COLOUR_EDGE_KERNEL = cv2.getGaussianKernel(COLOUR_EDGE_KERNEL_PX, COLOUR_EDGE_BLUR_PX, cv2.CV_32F)
"""That blur's 1-D kernel: applied with cv2.sepFilter2D straight from the 8-bit Lab window to
float32, without a float copy of the window first."""
COLOUR_EDGE_SEARCH_PX = 3.0
"""How far (px) along its normal an outline point may move onto a colour edge: the membership
edge it starts from is within a pixel or two of the outline."""
COLOUR_EDGE_MARGIN_PX = 4.0
"""Margin (px) of the smoothed window beyond the farthest sample: the kernel's reach and one
pixel of bilinear interpolation."""
DECISION_DISPLAY_CELL_PX = 8
"""Cell size (px) of the decision matrix as shown to the operator: 80 x 60 cells at 640 x 480."""
SKIN_LIKENESS_SOFTNESS = 0.3
"""Width of the likeness ramp as a share of its threshold (a soft edge, like the fruit
membership's, so that sensor noise does not flip pixels)."""
DARK_LIGHTNESS_LAB = 5.0
"""Added to L* before dividing by it, so that noise in near-black pixels gives no saturation."""
FRUIT_SATURATION = 0.1
FRUIT_SATURATION_SOFTNESS = 0.04
"""The generic fruit membership's threshold and ramp (warm chroma 5 +- 2) divided by a middle
lightness (L* 45 + 5): on the target's shaded side, whose chroma falls with its lightness,
warm saturation keeps the skin in the target's membership up to its outline."""


def saturation_of(chroma_lab: np.ndarray, lightness: np.ndarray) -> np.ndarray:
    """Chroma (or a chroma component, Lab units) per unit of L*: what shade leaves unchanged."""
    return chroma_lab / (lightness + DARK_LIGHTNESS_LAB)


INVERSE_LIGHTNESS_OF_U8 = (1.0 / (np.arange(256) * (100.0 / 255.0) + DARK_LIGHTNESS_LAB)).astype(
    np.float32
)
"""1 / (L* + DARK_LIGHTNESS_LAB) of each 8-bit L (cv2.LUT): `saturation_of` over a ROI as one
table look-up and one product per pixel, without a float L* plane."""


def chroma_along_u8(
    a_u8: np.ndarray, b_u8: np.ndarray, axis_deg: float, scale: float = 1.0, offset: float = 0.0
) -> np.ndarray:
    """scale * (a* cos(axis) + b* sin(axis)) + offset (float32) straight from OpenCV's 8-bit
    a and b planes (a* + 128, b* + 128): one cv2.addWeighted pass, where converting a and b
    to float a* and b* took four passes over the ROI and each projection three more."""
    c, s = math.cos(math.radians(axis_deg)), math.sin(math.radians(axis_deg))
    bias = offset - 128.0 * scale * (c + s)
    return cv2.addWeighted(a_u8, scale * c, b_u8, scale * s, bias, dtype=cv2.CV_32F)


@dataclass(frozen=True)
class RoiColour:
    """The colour planes of an image crop (origin x0, y0 px in the image), converted once per
    frame and shared by the boundary search, the colour checks and the skin model. Only the
    planes the membership needs at every pixel are made in float: L* enters it only as
    1 / (L* + DARK_LIGHTNESS_LAB), a* and b* only projected on a hue axis."""

    x0: int
    y0: int
    lab_u8: np.ndarray
    """The crop in OpenCV's 8-bit Lab encoding (H x W x 3 uint8); as float32 times
    LAB_UNITS_OF_LAB_U8, its differences are CIE76 colour differences."""
    a_u8: np.ndarray
    b_u8: np.ndarray
    """Its 8-bit a and b planes (a* + 128, b* + 128)."""
    inverse_lightness: np.ndarray
    """1 / (L* + DARK_LIGHTNESS_LAB) per pixel (float32)."""
    warm_chroma: np.ndarray
    """a* and b* on the detector's warm axis (`warm_chroma_of`)."""
    fruit: np.ndarray
    """Generic apple-colour membership (`fruit_probability`), unblurred."""

    @classmethod
    def of(cls, image_bgr: np.ndarray, x0: int, y0: int, x1: int, y1: int) -> RoiColour:
        """The crop [y0:y1, x0:x1] of a BGR frame, its 8-bit Lab planes split apart before
        anything is converted to float."""
        lab_u8 = cv2.cvtColor(image_bgr[y0:y1, x0:x1], cv2.COLOR_BGR2LAB)
        lightness_u8, a_u8, b_u8 = cv2.split(lab_u8)
        inverse_lightness = cv2.LUT(lightness_u8, INVERSE_LIGHTNESS_OF_U8)
        warm = chroma_along_u8(a_u8, b_u8, WARM_HUE_AXIS_DEG)
        fruit_ramp = chroma_along_u8(
            a_u8,
            b_u8,
            WARM_HUE_AXIS_DEG,
            1.0 / FRUIT_CHROMA_SOFTNESS_LAB,
            -FRUIT_CHROMA_LAB / FRUIT_CHROMA_SOFTNESS_LAB,
        )
        return cls(x0, y0, lab_u8, a_u8, b_u8, inverse_lightness, warm, logistic(fruit_ramp))


@dataclass(frozen=True)
class SkinColour:
    """The tracked apple's skin colour in CIE Lab: its mean hue (deg) and its median
    saturation along that hue (chroma along the hue per unit of L*).

    Saturation rather than chroma: shade scales an apple's chroma and lightness together, so
    its shaded side keeps the saturation of its sunlit side, while bark, posts and dry grass,
    warm enough to pass the generic fruit colour, have a fifth of it or less (a rendered
    outdoor frame: yellow skin 0.80-0.96 from the 5th to the 95th percentile; the other
    fruit-coloured pixels, trellis bark mostly, peak at 0.08-0.22)."""

    hue_deg: float
    saturation: float

    @classmethod
    def of(cls, lightness: np.ndarray, a_star: np.ndarray, b_star: np.ndarray) -> SkinColour:
        """The skin colour of pixels given by their L*, a* and b* (circular mean hue)."""
        mean = float(np.arctan2(b_star.sum(), a_star.sum()))
        along = a_star * np.cos(mean) + b_star * np.sin(mean)
        return cls(float(np.degrees(mean)), float(np.median(saturation_of(along, lightness))))

    def blended(self, other: SkinColour, rate: float) -> SkinColour:
        """A running average moved ``rate`` of the way towards ``other``."""
        difference = (other.hue_deg - self.hue_deg + 180.0) % 360.0 - 180.0
        return SkinColour(
            self.hue_deg + rate * difference,
            (1 - rate) * self.saturation + rate * other.saturation,
        )

    def likeness(self, colour: RoiColour, fraction: float) -> np.ndarray:
        """Per pixel of a ROI, in [0, 1] (float32): a logistic ramp of the saturation along
        this skin's hue, at ``fraction`` of the skin's."""
        threshold = max(fraction * self.saturation, 1e-3)
        softness = SKIN_LIKENESS_SOFTNESS * threshold
        along = chroma_along_u8(colour.a_u8, colour.b_u8, self.hue_deg, 1.0 / softness)
        ramp = cv2.multiply(along, colour.inverse_lightness)
        ramp -= np.float32(threshold / softness)
        return logistic(ramp)


class TrackerState(enum.StrEnum):
    """Where the tracker is in its cycle."""

    SEARCHING = "SEARCHING"
    SELECTING = "SELECTING"
    TRACKING = "TRACKING"
    LOST = "LOST"


@dataclass(frozen=True)
class TrackerConfig:
    """Tracking parameters (lengths relative to the target's radius unless in px)."""

    roi_scale: float = 1.6
    roi_growth: float = 1.5
    membership_threshold: float = 0.5
    membership_threshold_range: tuple[float, float] = (0.35, 0.8)
    membership_blur_px: float = 1.5
    annulus: tuple[float, float] = (0.85, 1.15)
    """Band around the predicted outline (x radius) where the target's boundary points are
    looked for once its size is known from a fit; points elsewhere (a leaf's edge across the
    apple, neighbours) would only dilute RANSAC's samples."""
    annulus_unsettled: tuple[float, float] = (0.6, 1.45)
    """The wider band right after a detection, whose radius is less accurate."""
    gate_scale: float = 0.2
    lost_gate_scale: float = 0.5
    reacquire_distance_scale: float = 0.75
    reacquire_radius_change: float = 1.6
    """A candidate re-selected after a loss may differ in radius from the lost target's last
    fit by up to this factor: that fit was often a partial one (it is why the target was lost)
    and the camera kept approaching while it coasted. The position test (within
    ``reacquire_distance_scale`` radii) is what keeps neighbours out."""
    min_gate_px: float = 8.0
    max_radius_change: float = 1.1
    max_radius_change_lost: float = 1.35
    axis_ratio_tolerance: float = 0.85
    min_visible_fraction: float = 0.2
    explicit_gate: float = 1.0
    """With an explicit expected point, the selected apple's centre must lie within this many
    expected radii of it: a neighbour seen more often must not win over a tapped apple."""
    expected_min_support: float = 0.2
    """Visible outline fraction an apple fitted at the expected point needs (the whole-image
    search asks for the detector's min_boundary_support, 0.5)."""

    skin_saturation_fraction: float = 0.35
    """Once the target's skin colour is learned, a pixel counts as the target's only if its
    saturation along the skin's hue is at least this share of the skin's (see SkinColour)."""

    colour_edges: bool = True
    """After the membership edges, move the outline onto the strongest colour change along each
    normal across which the membership falls (`refine_to_colour_edges`): the membership's fall
    weighs only warm chroma and sits a little inside the skin. Along the scripted approaches
    the median radius error goes from 0.17-0.49 % to 0.03-0.16 % in the built-in scenarios
    (the pale Fuji field target 2.7 % -> 1.7 %), for 10-20 % more time per frame."""
    decision_decay: float = 0.8
    five_dof: bool = False
    require_confirmation: bool = False
    seed: int = 0
    ransac: RansacConfig = field(default_factory=RansacConfig)


@dataclass(frozen=True)
class Roi:
    """A circular region of interest (px)."""

    x_px: float
    y_px: float
    radius_px: float


@dataclass(frozen=True)
class TrackResult:
    """What one frame gave: the state and why, and the target's features if it was found.

    ``features_px`` is (x0, y0, n20, n11, n02) in px / px^2; ``features`` the same in normalised
    coordinates (see ``server.engine.features``). ``visible_fraction`` is the share of the fitted
    ellipse's perimeter supported by boundary points, ``inlier_ratio`` the share of the used
    boundary points that lie on it.
    """

    t_s: float
    state: TrackerState
    reason: str
    ellipse_px: Ellipse | None = None
    features_px: np.ndarray | None = None
    features: np.ndarray | None = None
    inlier_ratio: float = 0.0
    visible_fraction: float = 0.0
    roi: Roi | None = None
    candidates: tuple[Candidate, ...] = ()
    selection: Candidate | None = None
    awaiting_confirmation: bool = False
    cycles: int = 0
    decision_map: np.ndarray | None = None
    """D / T after this frame on cells of DECISION_DISPLAY_CELL_PX px (>= 1: selectable)."""

    @property
    def tracked(self) -> bool:
        """Whether this frame produced features of the target."""
        return self.features is not None


def validate_frame(image_bgr: object, intrinsics: CameraIntrinsics) -> str | None:
    """Why a frame cannot be used (None if it can): wrong type, shape or dtype, black, saturated."""
    if not isinstance(image_bgr, np.ndarray):
        return f"frame is a {type(image_bgr).__name__}, not an image array"
    expected = (intrinsics.height_px, intrinsics.width_px, 3)
    if image_bgr.shape != expected:
        return f"frame has shape {image_bgr.shape}, expected {expected}"
    if image_bgr.dtype != np.uint8:
        return f"frame has dtype {image_bgr.dtype}, expected uint8"
    mean = float(np.mean(cv2.mean(image_bgr[::FRAME_CHECK_ROW_STRIDE])[:3]))
    if mean < BLACK_FRAME_MEAN_DN:
        return "frame is black"
    if mean > SATURATED_FRAME_MEAN_DN:
        return "frame is saturated"
    return None


def _crop_bounds(
    x_px: float, y_px: float, half_px: float, width_px: int, height_px: int
) -> tuple[int, int, int, int]:
    """x0, x1, y0, y1 (px, end exclusive) of the square of half-side ``half_px`` around a
    point, clipped to the frame."""
    return (
        int(max(0, x_px - half_px)),
        int(min(width_px, x_px + half_px + 1)),
        int(max(0, y_px - half_px)),
        int(min(height_px, y_px + half_px + 1)),
    )


def _squared_distances_px2(
    x0: int, x1: int, y0: int, y1: int, prior: Ellipse, step: int = 1
) -> np.ndarray:
    """Squared distance (px^2, float32) of every ``step``-th pixel of the crop [y0:y1, x0:x1]
    from the predicted centre: one pass over the crop (the sum of a column and a row of
    squares), and compared with squared radii no square root is needed."""
    dx2 = ((np.arange(x0, x1, step) - prior.xc) ** 2).astype(np.float32)
    dy2 = ((np.arange(y0, y1, step) - prior.yc) ** 2).astype(np.float32)
    return dy2[:, None] + dx2[None, :]


def ellipse_features_px(ellipse: Ellipse, five_dof: bool) -> np.ndarray:
    """(x0, y0, n20, n11, n02) in px of a fitted ellipse; with the paper's 5-DOF hypotheses
    (a ~ b, alpha = 0) the ellipse is replaced by the circle of the same area."""
    if five_dof:
        radius = float(np.sqrt(ellipse.semi_major * ellipse.semi_minor))
        ellipse = Ellipse(ellipse.xc, ellipse.yc, radius, radius, 0.0)
    return ellipse.features()


def ellipse_perimeter_px(ellipse: Ellipse) -> float:
    """Ramanujan's approximation of an ellipse's perimeter (px)."""
    a, b = ellipse.semi_major, ellipse.semi_minor
    h = ((a - b) / (a + b)) ** 2
    return float(np.pi * (a + b) * (1 + 3 * h / (10 + np.sqrt(4 - 3 * h))))


class AppleTracker:
    """Detector, decision matrix and ROI tracker for one target apple."""

    def __init__(
        self,
        intrinsics: CameraIntrinsics,
        detector_config: DetectorConfig,
        expected_radius_px: float,
        config: TrackerConfig | None = None,
        decision_config: DecisionConfig | None = None,
    ) -> None:
        self.intrinsics = intrinsics
        self.detector_config = detector_config
        self.config = config or TrackerConfig()
        self.expected_radius_px = expected_radius_px
        self.decision = DecisionMatrix(intrinsics.width_px, intrinsics.height_px, decision_config)
        self.decision.set_principal_point(intrinsics.cx_px, intrinsics.cy_px)
        self._rng = np.random.default_rng(self.config.seed)
        self.state = TrackerState.SEARCHING
        self.reason = "waiting for the first frame"
        self._target: Ellipse | None = None
        self._velocity_px_s = np.zeros(2)
        self._last_t_s: float | None = None
        self._roi_radius_px = 0.0
        self._pending: Selection | None = None
        self._settled = False
        """Whether the target's size is known from a fit (not only from a detection)."""
        self._skin: SkinColour | None = None
        self._lost_target: Ellipse | None = None
        self._explicit = False
        self._candidates: tuple[Candidate, ...] = ()
        self.restart()

    def restart(
        self, x_px: float | None = None, y_px: float | None = None, r_px: float | None = None
    ) -> None:
        """Search again, expecting the target at (x, y) px (default: the principal point) with
        radius r px (default: the expected radius). Given a point (a tap, the planner's model,
        the lost target's place), only an apple there may be selected (``explicit_gate``);
        without one, any apple may."""
        self._explicit = x_px is not None and y_px is not None
        x = self.intrinsics.cx_px if x_px is None else x_px
        y = self.intrinsics.cy_px if y_px is None else y_px
        self.decision.reset(Expectation(x, y, self.expected_radius_px if r_px is None else r_px))
        self._lost_target = None
        self._target = None
        self._pending = None
        self._velocity_px_s = np.zeros(2)
        self._set_state(TrackerState.SEARCHING, f"searching near ({x:.0f}, {y:.0f}) px")

    def pick(self, x_px: float, y_px: float) -> None:
        """The operator tapped (x, y) px: select the apple there (D restarts at that point)."""
        if not (np.isfinite(x_px) and np.isfinite(y_px)):
            raise ValueError("picked point must be finite")
        self.restart(x_px, y_px)
        self.reason = f"operator picked ({x_px:.0f}, {y_px:.0f}) px"

    def select_candidate(self, candidate: Candidate) -> None:
        """The operator chose a candidate outright: track it now."""
        self._begin_tracking(candidate, "operator selected a candidate")

    def confirm(self) -> bool:
        """Confirm the pending automatic selection; False if there is none."""
        if self._pending is None:
            return False
        self._begin_tracking(self._pending.candidate, "operator confirmed the selection")
        return True

    def decision_map(self) -> np.ndarray:
        """D / T on cells of DECISION_DISPLAY_CELL_PX px (see `DecisionMatrix.display`)."""
        return self.decision.display(DECISION_DISPLAY_CELL_PX)

    def process(self, image_bgr: np.ndarray, t_s: float) -> TrackResult:
        """Run one cycle on a frame taken at t_s (s). Never raises for bad frames: they give LOST
        (when tracking) or keep the state, with the reason."""
        problem = validate_frame(image_bgr, self.intrinsics)
        if problem is not None:
            if self.state is TrackerState.TRACKING:
                self._set_state(TrackerState.LOST, problem)
            else:
                self.reason = problem
            return self._result(t_s)
        if self.state in (TrackerState.SEARCHING, TrackerState.SELECTING):
            result = self._acquire(image_bgr, t_s)
        else:
            result = self._track(image_bgr, t_s)
        self._last_t_s = t_s
        return result

    def _acquire(self, image_bgr: np.ndarray, t_s: float) -> TrackResult:
        candidates = detect_candidates(image_bgr, self.detector_config)
        self._candidates = tuple(candidates + self._expected_apple(image_bgr, candidates))
        selection = self.decision.update(self._candidates)
        if selection is None:
            self._set_state(
                TrackerState.SELECTING,
                f"cycle {self.decision.cycles}: {len(self._candidates)} candidates, "
                f"max D {self.decision.peak()[0]:.2f} <= T {self.decision.config.threshold}",
            )
            return self._result(t_s)
        expectation = self.decision.expectation
        chosen = selection.candidate
        if (
            self._explicit
            and self._lost_target is None
            and expectation is not None
            and np.hypot(chosen.x_px - expectation.x_px, chosen.y_px - expectation.y_px)
            > self.config.explicit_gate * expectation.r_px
        ):
            self._set_state(
                TrackerState.SELECTING,
                f"candidate at ({chosen.x_px:.0f}, {chosen.y_px:.0f}) px is not at the expected "
                f"point ({expectation.x_px:.0f}, {expectation.y_px:.0f}); still searching",
            )
            return self._result(t_s)
        if self._lost_target is not None and not self._is_lost_target(selection.candidate):
            candidate = self._lost_target_candidate()
            if candidate is None:
                refused = selection.candidate
                self._set_state(
                    TrackerState.SELECTING,
                    f"candidate at ({refused.x_px:.0f}, {refused.y_px:.0f}) px is not the lost "
                    "target; still searching (pick an apple to choose another)",
                )
                return self._result(t_s)
            selection = replace(selection, candidate=candidate)
        if self.config.require_confirmation:
            self._pending = selection
            self._set_state(TrackerState.SELECTING, "selected; waiting for operator confirmation")
            return self._result(t_s)
        self._begin_tracking(
            selection.candidate, f"selected after {selection.cycles} cycles (max D > T)"
        )
        return self._track(image_bgr, t_s)

    def _expected_apple(self, image_bgr: np.ndarray, found: list[Candidate]) -> list[Candidate]:
        """The apple at the expected point (the planner's model, the operator's tap, the lost
        target's last position), found by the tracker's own ROI fit rather than by the Hough
        search: a leaf across the middle of an expected apple leaves two crescents whose
        circle the Hough accumulator misses but RANSAC joins, and where an apple is expected
        a partial outline is evidence enough. At most one candidate, none if the whole-image
        search already found one there or the fit is not a plausible apple at that point."""
        expectation = self.decision.expectation
        if expectation is None:
            return []
        x, y, r = expectation.x_px, expectation.y_px, expectation.r_px
        if any(np.hypot(c.x_px - x, c.y_px - y) < 0.5 * r for c in found):
            return []
        prior = Ellipse(x, y, r, r, 0.0)
        fit, _ = self._fit_in_roi(image_bgr, Roi(x, y, self.config.roi_scale * r), prior)
        if fit is None:
            return []
        e = fit.ellipse
        radius = float(np.sqrt(e.semi_major * e.semi_minor))
        limit = self.config.max_radius_change_lost
        visible = self._visible_fraction(fit)
        if (
            np.hypot(e.xc - x, e.yc - y) >= 0.5 * r
            or not 1 / limit <= radius / r <= limit
            or visible < self.config.expected_min_support
        ):
            return []
        return [Candidate(e.xc, e.yc, radius, visible)]

    def _lost_target_candidate(self) -> Candidate | None:
        """This cycle's candidate that can be the lost apple and where D exceeds T, if any: D's
        highest peak may belong to a neighbour, which must not be taken instead."""
        threshold = self.decision.config.threshold
        eligible = [
            c
            for c in self._candidates
            if self._is_lost_target(c) and self.decision.value_at(c.x_px, c.y_px) > threshold
        ]
        return max(eligible, key=lambda c: self.decision.value_at(c.x_px, c.y_px), default=None)

    def _is_lost_target(self, candidate: Candidate) -> bool:
        """Whether a re-selected candidate can be the apple that was lost (where it was, the
        same size): after a reset the tracker never silently switches to a neighbour."""
        lost = self._lost_target
        assert lost is not None
        radius = float(np.sqrt(lost.semi_major * lost.semi_minor))
        moved = np.hypot(candidate.x_px - lost.xc, candidate.y_px - lost.yc)
        ratio = candidate.r_px / radius
        limit = self.config.reacquire_radius_change
        return bool(
            moved <= self.config.reacquire_distance_scale * radius and 1 / limit <= ratio <= limit
        )

    def _begin_tracking(self, candidate: Candidate, reason: str) -> None:
        r = candidate.r_px
        self._target = Ellipse(candidate.x_px, candidate.y_px, r, r, 0.0)
        self._velocity_px_s = np.zeros(2)
        self._roi_radius_px = self.config.roi_scale * r
        self._pending = None
        self._settled = False
        self._skin = None
        self._lost_target = None
        self._set_state(TrackerState.TRACKING, reason)

    def _predicted(self, t_s: float) -> Ellipse:
        assert self._target is not None
        dt = 0.0 if self._last_t_s is None else max(0.0, t_s - self._last_t_s)
        dx, dy = self._velocity_px_s * dt
        return replace(self._target, xc=self._target.xc + dx, yc=self._target.yc + dy)

    def _track(self, image_bgr: np.ndarray, t_s: float) -> TrackResult:
        prior = self._predicted(t_s)
        roi = Roi(prior.xc, prior.yc, self._roi_radius_px)
        fit, colour = self._fit_in_roi(image_bgr, roi, prior)
        failure = self._inconsistency(fit, prior) if fit is not None else "no outline in the ROI"
        if failure is not None:
            return self._lose(t_s, roi, failure)
        assert fit is not None and colour is not None
        self._accept(fit, t_s)
        self._learn_skin(colour, fit.ellipse)
        visible = self._visible_fraction(fit)
        features_px = ellipse_features_px(fit.ellipse, self.config.five_dof)
        reason = "tracking" if self.state is TrackerState.TRACKING else "re-acquired in the ROI"
        self._set_state(TrackerState.TRACKING, reason)
        return replace(
            self._result(t_s),
            ellipse_px=fit.ellipse,
            features_px=features_px,
            features=self._normalised(features_px),
            inlier_ratio=fit.inlier_ratio,
            visible_fraction=visible,
            roi=roi,
        )

    def _lose(self, t_s: float, roi: Roi, failure: str) -> TrackResult:
        height, width = self.intrinsics.height_px, self.intrinsics.width_px
        if self._roi_radius_px >= np.hypot(width, height):
            lost = self._target
            assert lost is not None
            self.restart(lost.xc, lost.yc, float(np.sqrt(lost.semi_major * lost.semi_minor)))
            self._lost_target = lost
            self.reason = f"ROI covers the image and the target is gone ({failure}); searching"
            return self._result(t_s)
        self._roi_radius_px *= self.config.roi_growth
        self._velocity_px_s = np.zeros(2)
        self._set_state(TrackerState.LOST, f"{failure}; ROI grown to {self._roi_radius_px:.0f} px")
        return replace(self._result(t_s), roi=roi)

    def _accept(self, fit: EllipseFit, t_s: float) -> None:
        assert self._target is not None
        if (
            self._last_t_s is not None
            and t_s > self._last_t_s
            and self.state is TrackerState.TRACKING
        ):
            step = np.array([fit.ellipse.xc - self._target.xc, fit.ellipse.yc - self._target.yc])
            self._velocity_px_s = 0.5 * self._velocity_px_s + 0.5 * step / (t_s - self._last_t_s)
        self._target = fit.ellipse
        self._settled = True
        radius = np.sqrt(fit.ellipse.semi_major * fit.ellipse.semi_minor)
        self._roi_radius_px = self.config.roi_scale * radius
        self.decision.reinforce(fit.ellipse.xc, fit.ellipse.yc, radius, self.config.decision_decay)

    def _fit_in_roi(
        self, image_bgr: np.ndarray, roi: Roi, prior: Ellipse
    ) -> tuple[EllipseFit | None, RoiColour | None]:
        """The target's ellipse fitted in the ROI (None if none fits) and the ROI's colour."""
        boundary = self._boundary_points(image_bgr, roi, prior)
        if boundary is None:
            return None, None
        points, membership, colour = boundary
        prior_radius = np.sqrt(prior.semi_major * prior.semi_minor)
        gate = max(self.config.gate_scale * prior_radius, self.config.min_gate_px)
        radius_factor = self.config.max_radius_change
        if self.state is TrackerState.LOST:
            gate = max(gate, self.config.lost_gate_scale * prior_radius)
        if self.state is TrackerState.LOST or not self._settled:
            radius_factor = self.config.max_radius_change_lost
        ransac = replace(
            self.config.ransac,
            min_axis_ratio=self._min_axis_ratio(prior),
            max_radius_factor=radius_factor,
        )
        fit = ransac_ellipse(points, self._rng, ransac, prior=prior, gate_px=gate)
        if fit is None:
            return None, colour
        fit = refine_to_edges(fit, membership, (colour.x0, colour.y0))
        if self.config.colour_edges:
            fit = self._on_colour_edges(fit, colour, membership)
        return fit, colour

    def _on_colour_edges(
        self, fit: EllipseFit, colour: RoiColour, membership: np.ndarray
    ) -> EllipseFit:
        """`refine_to_colour_edges` on the crop's Lab planes, smoothed only in the window the
        outline's normals reach (the outline's bounding box and the normals' reach)."""
        reach = COLOUR_EDGE_SEARCH_PX + COLOUR_EDGE_MARGIN_PX
        origin = np.array([colour.x0, colour.y0])
        low = np.maximum(np.floor(fit.inliers.min(axis=0) - origin - reach), 0).astype(int)
        high = np.ceil(fit.inliers.max(axis=0) - origin + reach).astype(int) + 1
        window = colour.lab_u8[low[1] : high[1], low[0] : high[0]]
        if min(window.shape[:2]) < COLOUR_EDGE_KERNEL_PX:
            return fit
        smoothed = cv2.sepFilter2D(window, cv2.CV_32F, COLOUR_EDGE_KERNEL, COLOUR_EDGE_KERNEL)
        window_origin = (colour.x0 + int(low[0]), colour.y0 + int(low[1]))
        return refine_to_colour_edges(
            fit,
            smoothed,
            window_origin,
            LAB_UNITS_OF_LAB_U8,
            membership,
            (colour.x0, colour.y0),
            search_px=COLOUR_EDGE_SEARCH_PX,
        )

    def _boundary_points(
        self, image_bgr: np.ndarray, roi: Roi, prior: Ellipse
    ) -> tuple[np.ndarray, np.ndarray, RoiColour] | None:
        """Chain-code boundary points (px) of the apple-coloured regions in the ROI that belong
        to the target (those whose contour runs mostly near the predicted outline), with the
        membership map and colour planes of the crop they were found in.

        Once the target's size is known from a fit, boundary points are kept only in the narrow
        band around the predicted outline (`TrackerConfig.annulus`), so the colour planes are
        made only for the square that holds the band and the refinements' reach
        (`BAND_CROP_MARGIN_PX`): about 60 % of the ROI's pixels for a large apple. The membership
        threshold's surroundings, out to the ROI's edge, are sampled sparsely instead
        (`_membership_threshold`)."""
        height, width = image_bgr.shape[:2]
        prior_radius = float(np.sqrt(prior.semi_major * prior.semi_minor))
        half = roi.radius_px
        if self._settled:
            half = min(half, self.config.annulus[1] * prior_radius + BAND_CROP_MARGIN_PX)
        x0, x1, y0, y1 = _crop_bounds(prior.xc, prior.yc, half, width, height)
        if x1 - x0 < 8 or y1 - y0 < 8:
            return None
        colour = RoiColour.of(image_bgr, x0, y0, x1, y1)
        membership = cv2.GaussianBlur(
            self._target_membership(colour), (0, 0), self.config.membership_blur_px
        )
        squared_distance = _squared_distances_px2(x0, x1, y0, y1, prior)
        threshold = self._membership_threshold(image_bgr, roi, prior, membership, squared_distance)
        mask = (membership > threshold) & (squared_distance <= np.float32(roi.radius_px**2))
        mask = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_OPEN, OPENING_KERNEL)
        contours, _ = cv2.findContours(mask, cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE, offset=(x0, y0))
        points = self._target_boundary(contours, prior, (width, height))
        if points is None or len(points) < 6:
            return None
        return points, membership, colour

    def _min_axis_ratio(self, prior: Ellipse) -> float:
        """Least minor/major axis ratio an apple's image can have at the predicted position.

        A sphere seen at an angle theta off the optical axis projects to an ellipse with axis
        ratio about cos(theta) = 1 / sqrt(1 + x^2 + y^2) (x, y normalised); apples are not
        perfect spheres, hence the tolerance. Elongated fits are outlines that ran up a stem or
        along a branch."""
        x, y = self.intrinsics.to_normalised(np.array([prior.xc, prior.yc]))
        return self.config.axis_ratio_tolerance / float(np.sqrt(1.0 + x * x + y * y))

    def _target_membership(self, colour: RoiColour) -> np.ndarray:
        """Apple-colour membership of the ROI's pixels (float32 in [0, 1]). Once the target's
        skin is learned: the generic fruit colour or warm saturation (for the shaded side, see
        FRUIT_SATURATION), weighted by how close their saturation along the skin's hue comes to
        the skin's (see ``skin_saturation_fraction``)."""
        if self._skin is None:
            return colour.fruit
        likeness = self._skin.likeness(colour, self.config.skin_saturation_fraction)
        shaded_ramp = cv2.multiply(
            colour.warm_chroma, colour.inverse_lightness, scale=1.0 / FRUIT_SATURATION_SOFTNESS
        )
        shaded_ramp -= np.float32(FRUIT_SATURATION / FRUIT_SATURATION_SOFTNESS)
        shaded_fruit = logistic(shaded_ramp)
        np.maximum(colour.fruit, shaded_fruit, out=shaded_fruit)
        shaded_fruit *= likeness
        return shaded_fruit

    def _learn_skin(self, colour: RoiColour, ellipse: Ellipse) -> None:
        """Follow the target's skin colour from the inner part of the fitted outline (a
        running average): its mean hue and its median saturation along that hue. Only
        fruit-coloured pixels of a trusted hue count: a leaf over the apple's middle is not its
        skin. The skin is not one hue: a bicolour apple's blush and a shaded limb lie outside
        the hues of its middle, so the skin weighs the membership (`_target_membership`)
        rather than vetoing outline points by hue (which dropped a shaded red limb's whole arc
        and left the fit on the lit crescent's inner edge: `outdoor-wind` seed 5)."""
        radius = 0.7 * np.sqrt(ellipse.semi_major * ellipse.semi_minor)
        height, width = colour.fruit.shape
        cx, cy = ellipse.xc - colour.x0, ellipse.yc - colour.y0
        x0, x1 = int(max(0, cx - radius)), int(min(width, cx + radius + 1))
        y0, y1 = int(max(0, cy - radius)), int(min(height, cy + radius + 1))
        if x1 - x0 < 4 or y1 - y0 < 4:
            return
        step = STATISTICS_STEP_PX
        window = (slice(y0, y1, step), slice(x0, x1, step))
        lightness, a_star, b_star = lab_planes_of_u8(np.ascontiguousarray(colour.lab_u8[window]))
        yy, xx = np.ogrid[y0:y1:step, x0:x1:step]
        inside = (xx - cx) ** 2 + (yy - cy) ** 2 <= radius**2
        chroma = np.hypot(a_star, b_star)
        skin = inside & (chroma > MIN_CHROMA_FOR_HUE) & (colour.fruit[window] > 0.5)
        if np.count_nonzero(skin) < 20:
            return
        seen = SkinColour.of(lightness[skin], a_star[skin], b_star[skin])
        self._skin = seen if self._skin is None else self._skin.blended(seen, SKIN_LEARNING_RATE)

    def _membership_threshold(
        self,
        image_bgr: np.ndarray,
        roi: Roi,
        prior: Ellipse,
        membership: np.ndarray,
        squared_distance_px2: np.ndarray,
    ) -> float:
        """Half-way between the apple's membership (inside half the predicted radius, from the
        crop's blurred ``membership``, whose pixels lie at ``squared_distance_px2`` from the
        predicted centre) and its surroundings' (a ring outside it, sampled from the frame every
        SURROUNDINGS_STEP_PX), so that greyish bark or a noisy backdrop next to the apple does
        not merge with it; bounded so that a poor estimate cannot run away."""
        radius2 = prior.semi_major * prior.semi_minor
        step = STATISTICS_STEP_PX
        inside = membership[::step, ::step][
            squared_distance_px2[::step, ::step] <= np.float32(0.5**2 * radius2)
        ]
        outside = self._surroundings_membership(image_bgr, roi, prior)
        if inside.size == 0 or outside.size == 0:
            return self.config.membership_threshold
        midpoint = 0.5 * (float(np.median(inside)) + float(np.median(outside)))
        low, high = self.config.membership_threshold_range
        return min(max(midpoint, low), high)

    def _surroundings_membership(
        self, image_bgr: np.ndarray, roi: Roi, prior: Ellipse
    ) -> np.ndarray:
        """The target membership (unblurred) of every SURROUNDINGS_STEP_PX-th pixel of the ROI
        in the SURROUNDINGS_RING around the predicted centre: what lies next to the
        apple, for the threshold. A sparse sample of the frame rather than a crop of the
        ROI's planes, which end short of the ring once the band is narrow."""
        height, width = image_bgr.shape[:2]
        radius = float(np.sqrt(prior.semi_major * prior.semi_minor))
        inner, outer = SURROUNDINGS_RING
        x0, x1, y0, y1 = _crop_bounds(
            prior.xc, prior.yc, min(roi.radius_px, outer * radius), width, height
        )
        step = SURROUNDINGS_STEP_PX
        sample = np.ascontiguousarray(image_bgr[y0:y1:step, x0:x1:step])
        colour = RoiColour.of(sample, 0, 0, sample.shape[1], sample.shape[0])
        distance2 = _squared_distances_px2(x0, x1, y0, y1, prior, step)
        ring = (distance2 >= np.float32((inner * radius) ** 2)) & (
            distance2 <= np.float32((outer * radius) ** 2)
        )
        return self._target_membership(colour)[ring]

    def _target_boundary(
        self, contours: Sequence[np.ndarray], prior: Ellipse, size: tuple[int, int]
    ) -> np.ndarray | None:
        """The points (px) of the contours that lie near the predicted outline (in the band)
        and off the frame's border, from the contours at least 30 % of whose points do. All
        contours are tested at once, on their points concatenated: a large ROI's noise leaves
        hundreds of small contours, which one by one cost more than the test."""
        if not contours:
            return None
        prior_radius = np.sqrt(prior.semi_major * prior.semi_minor)
        band = self.config.annulus if self._settled else self.config.annulus_unsettled
        inner, outer = band[0] * prior_radius, band[1] * prior_radius
        lengths = np.array([len(contour) for contour in contours])
        points = np.concatenate(contours).reshape(-1, 2).astype(np.float64)
        on_border = (
            (points[:, 0] <= 0)
            | (points[:, 1] <= 0)
            | (points[:, 0] >= size[0] - 1)
            | (points[:, 1] >= size[1] - 1)
        )
        distance = np.hypot(points[:, 0] - prior.xc, points[:, 1] - prior.yc)
        near = (distance >= inner) & (distance <= outer) & ~on_border
        starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
        near_counts = np.add.reduceat(near.astype(np.int64), starts)
        kept = (near_counts >= 0.3 * lengths) & (near_counts >= 6)
        if not kept.any():
            return None
        return points[near & np.repeat(kept, lengths)]

    def _inconsistency(self, fit: EllipseFit, prior: Ellipse) -> str | None:
        """Why a fit cannot be the tracked apple (None if it can)."""
        radius = np.sqrt(fit.ellipse.semi_major * fit.ellipse.semi_minor)
        prior_radius = np.sqrt(prior.semi_major * prior.semi_minor)
        ratio = radius / prior_radius
        settled = self._settled and self.state is TrackerState.TRACKING
        limit = self.config.max_radius_change if settled else self.config.max_radius_change_lost
        if not 1 / limit <= ratio <= limit:
            return f"fitted radius changed by a factor {ratio:.2f}"
        if self._visible_fraction(fit) < self.config.min_visible_fraction:
            return f"only {self._visible_fraction(fit):.0%} of the outline visible"
        return None

    def _visible_fraction(self, fit: EllipseFit) -> float:
        return float(min(1.0, len(fit.inliers) / ellipse_perimeter_px(fit.ellipse)))

    def _normalised(self, features_px: np.ndarray) -> np.ndarray:
        xy = self.intrinsics.to_normalised(features_px[:2])
        moments = self.intrinsics.moments_to_normalised(*features_px[2:])
        return np.concatenate([xy, moments])

    def _set_state(self, state: TrackerState, reason: str) -> None:
        self.state = state
        self.reason = reason

    def _result(self, t_s: float) -> TrackResult:
        return TrackResult(
            t_s=t_s,
            state=self.state,
            reason=self.reason,
            candidates=self._candidates,
            selection=None if self._pending is None else self._pending.candidate,
            awaiting_confirmation=self._pending is not None,
            cycles=self.decision.cycles,
            decision_map=self.decision_map(),
        )
