"""The decision matrix D that picks the target apple among the detector's candidates.

After Häni & Isler, section "The Visual Feature Tracker", with the slips of the printed text
corrected (see the paper's README):

- D starts as a Gaussian kernel of the expected projection radius r_p at the expected image point
  (the principal point, or where the operator tapped).
- Each cycle the candidates are sorted by the confidence score
  c_s = |(x - x0)/x_p| + |(y - y0)/y_p| + |(r - r0)/r0| (smaller is better), given the weights
  w_i = i / sum(i) with the best-ranked candidate getting the largest i, and the kernels
  K_i(x, y) = w_i exp(-((x - x_i)^2 + (y - y_i)^2) / (2 r_i^2)) are added to D.
- The target is selected when max D > T.

Two documented choices keep the paper's requirement that selection takes 2 to 5 cycles in any
scene: only the ``max_candidates`` best candidates enter a cycle (with all N candidates the best
weight 2/(N+1) would make selection time grow with clutter), and the position terms of c_s are
divided by the principal point's coordinates (x_p, y_p) rather than by the expected point's, which
the paper's formula does and which blows up for a point tapped near the image border. With the
defaults (prior 0.8, T = 1.9, at most 5 candidates) a consistently detected apple at the
expected point is selected after 2 cycles when it is alone and after at most 5 among any number
of candidates; one far from the expected point needs at most 5 cycles among up to 4 candidates
and more among more. The prior is that strong on purpose: the expectation comes from the
planner's model or the operator's tap, and an apple there that the detector misses in some
frames (partly occluded) must still win against a neighbour that is seen every time.

D lives on a grid downsampled by ``downsample`` (px per cell) so that an update costs well under
a millisecond; coordinates in and out are image pixels.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np

KERNEL_EXTENT_SIGMA = 3.0


class CircleCandidate(Protocol):
    """What the decision matrix needs of a detection: centre and radius (px)."""

    @property
    def x_px(self) -> float: ...

    @property
    def y_px(self) -> float: ...

    @property
    def r_px(self) -> float: ...


@dataclass(frozen=True)
class Expectation:
    """Where the target apple is expected in the image and how big (px)."""

    x_px: float
    y_px: float
    r_px: float


@dataclass(frozen=True)
class DecisionConfig:
    """Parameters of the decision matrix (see the module docstring for the defaults' reason)."""

    downsample: int = 2
    prior_amplitude: float = 0.8
    threshold: float = 1.9
    max_candidates: int = 5

    def __post_init__(self) -> None:
        if self.downsample < 1 or self.max_candidates < 1:
            raise ValueError("downsample and max_candidates must be at least 1")
        if not 0.0 <= self.prior_amplitude < self.threshold:
            raise ValueError("the prior must lie below the selection threshold")


@dataclass(frozen=True)
class Selection:
    """The outcome of a cycle that met the criterion: the chosen candidate and D's peak."""

    candidate: CircleCandidate
    peak_value: float
    peak_x_px: float
    peak_y_px: float
    cycles: int


def confidence_score(
    candidate: CircleCandidate, expectation: Expectation, principal_point_px: tuple[float, float]
) -> float:
    """The paper's c_s: relative distance of a candidate to the expectation (smaller is better)."""
    xp, yp = principal_point_px
    return (
        abs((candidate.x_px - expectation.x_px) / xp)
        + abs((candidate.y_px - expectation.y_px) / yp)
        + abs((candidate.r_px - expectation.r_px) / expectation.r_px)
    )


def rank_weights(n: int) -> np.ndarray:
    """Weights w_i = i / sum(i), ordered best first: (n, n-1, ..., 1) / (n (n + 1) / 2)."""
    ranks = np.arange(n, 0, -1, dtype=float)
    return ranks / ranks.sum()


class DecisionMatrix:
    """Accumulates evidence over cycles and selects the target (one instance per tracker)."""

    def __init__(self, width_px: int, height_px: int, config: DecisionConfig | None = None):
        self.config = config or DecisionConfig()
        self.width_px, self.height_px = width_px, height_px
        step = self.config.downsample
        self._cols = (np.arange((width_px + step - 1) // step) + 0.5) * step - 0.5
        self._rows = (np.arange((height_px + step - 1) // step) + 0.5) * step - 0.5
        self._principal_point = ((width_px - 1) / 2.0, (height_px - 1) / 2.0)
        self.values = np.zeros((self._rows.size, self._cols.size))
        self.expectation: Expectation | None = None
        self.cycles = 0

    def set_principal_point(self, cx_px: float, cy_px: float) -> None:
        """Use the camera's principal point for the confidence score's normalisation."""
        self._principal_point = (cx_px, cy_px)

    def reset(self, expectation: Expectation) -> None:
        """Start over: D = the prior kernel at the expected point, zero cycles."""
        self.values[:] = 0.0
        self.expectation = expectation
        self.cycles = 0
        self._add_kernel(
            expectation.x_px, expectation.y_px, expectation.r_px, self.config.prior_amplitude
        )

    def ranked(self, candidates: Sequence[CircleCandidate]) -> list[CircleCandidate]:
        """The candidates that enter a cycle, best first by the confidence score."""
        if self.expectation is None:
            raise RuntimeError("reset the decision matrix with an expectation first")
        expectation = self.expectation
        ordered = sorted(
            candidates, key=lambda c: confidence_score(c, expectation, self._principal_point)
        )
        return ordered[: self.config.max_candidates]

    def update(self, candidates: Sequence[CircleCandidate]) -> Selection | None:
        """One cycle: add the weighted kernels of the best candidates; select when max D > T.

        The selected apple is the candidate of this cycle at D's peak (the peak within its
        radius), the best-ranked one when several discs hold the peak: a small candidate
        inside an apple (its specular highlight, a lit patch of its skin) pulls the peak
        towards itself with its narrow kernel, but the apple matches the expectation better.
        When the peak's apple was missed in this frame, the selection waits for the next
        cycle."""
        ranked = self.ranked(candidates)
        self.cycles += 1
        for candidate, weight in zip(ranked, rank_weights(len(ranked)), strict=True):
            self._add_kernel(candidate.x_px, candidate.y_px, candidate.r_px, weight)
        peak_value, peak_x, peak_y = self.peak()
        if peak_value <= self.config.threshold or not ranked:
            return None
        at_peak = [c for c in ranked if np.hypot(c.x_px - peak_x, c.y_px - peak_y) <= c.r_px]
        if not at_peak:
            return None
        return Selection(at_peak[0], peak_value, peak_x, peak_y, self.cycles)

    def reinforce(self, x_px: float, y_px: float, r_px: float, decay: float) -> None:
        """While tracking: fade the old evidence by ``decay`` and add a unit kernel at the target,
        so that D remembers where the selected apple has been (the paper's I_{k-1} memory)."""
        self.values *= decay
        self._add_kernel(x_px, y_px, r_px, 1.0)

    def peak(self) -> tuple[float, float, float]:
        """max D and where it is (px)."""
        row, col = np.unravel_index(int(np.argmax(self.values)), self.values.shape)
        return float(self.values[row, col]), float(self._cols[col]), float(self._rows[row])

    def display(self, cell_px: int) -> np.ndarray:
        """D / T on square cells of about ``cell_px`` px (float32, read-only), each cell the
        maximum of the grid cells it covers: small enough to send to an operator's screen several
        times a second, and cells >= 1 are where an apple would be selected."""
        factor = max(1, cell_px // self.config.downsample)
        block_max = cv2.dilate(
            self.values.astype(np.float32), np.ones((factor, factor), np.uint8), anchor=(0, 0)
        )
        shown = block_max[::factor, ::factor] / np.float32(self.config.threshold)
        shown.flags.writeable = False
        return shown

    def value_at(self, x_px: float, y_px: float) -> float:
        """D at the grid cell containing an image point."""
        step = self.config.downsample
        row = int(min(max(y_px // step, 0), self._rows.size - 1))
        col = int(min(max(x_px // step, 0), self._cols.size - 1))
        return float(self.values[row, col])

    def _add_kernel(self, x_px: float, y_px: float, sigma_px: float, amplitude: float) -> None:
        extent = KERNEL_EXTENT_SIGMA * sigma_px
        col_mask = np.abs(self._cols - x_px) <= extent
        row_mask = np.abs(self._rows - y_px) <= extent
        if not col_mask.any() or not row_mask.any():
            return
        cols, rows = self._cols[col_mask], self._rows[row_mask]
        gx = np.exp(-((cols - x_px) ** 2) / (2.0 * sigma_px**2))
        gy = np.exp(-((rows - y_px) ** 2) / (2.0 * sigma_px**2))
        c0, r0 = int(np.argmax(col_mask)), int(np.argmax(row_mask))
        self.values[r0 : r0 + rows.size, c0 : c0 + cols.size] += np.outer(amplitude * gy, gx)
