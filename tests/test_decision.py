"""Decision-matrix arithmetic against values worked out by hand."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from server.engine.decision import (
    DecisionConfig,
    DecisionMatrix,
    Expectation,
    confidence_score,
    rank_weights,
)


@dataclass(frozen=True)
class Circle:
    x_px: float
    y_px: float
    r_px: float


def test_rank_weights_give_the_best_the_largest_share() -> None:
    assert rank_weights(1) == pytest.approx([1.0])
    assert rank_weights(3) == pytest.approx([3 / 6, 2 / 6, 1 / 6])
    assert rank_weights(4) == pytest.approx([0.4, 0.3, 0.2, 0.1])


def test_confidence_score_by_hand() -> None:
    expectation = Expectation(320.0, 240.0, 40.0)
    candidate = Circle(352.0, 216.0, 50.0)
    # |32 / 320| + |-24 / 240| + |10 / 40| with the principal point (320, 240)
    assert confidence_score(candidate, expectation, (320.0, 240.0)) == pytest.approx(
        0.1 + 0.1 + 0.25
    )


def test_prior_kernel_is_a_gaussian_of_the_expected_radius() -> None:
    matrix = DecisionMatrix(640, 480, DecisionConfig(downsample=1, prior_amplitude=0.25))
    matrix.reset(Expectation(100.0, 200.0, 20.0))
    assert matrix.values[200, 100] == pytest.approx(0.25)
    assert matrix.values[200, 120] == pytest.approx(0.25 * np.exp(-0.5))
    assert matrix.values[230, 100] == pytest.approx(0.25 * np.exp(-(30.0**2) / 800.0))
    assert matrix.values[200, 200] == 0.0  # beyond 3 sigma


def test_kernels_add_with_rank_weights() -> None:
    matrix = DecisionMatrix(640, 480, DecisionConfig(downsample=1, prior_amplitude=0.25))
    matrix.reset(Expectation(320.0, 240.0, 40.0))
    near = Circle(320.0, 240.0, 40.0)
    far = Circle(500.0, 100.0, 30.0)
    assert matrix.update([far, near]) is None
    # near ranks first (c_s = 0): weight 2/3 on top of the prior; far gets 1/3
    assert matrix.values[240, 320] == pytest.approx(0.25 + 2 / 3, abs=1e-9)
    assert matrix.values[100, 500] == pytest.approx(1 / 3, abs=1e-9)


@pytest.mark.parametrize(
    ("n_candidates", "target_x"),
    [(n, 320.0) for n in (1, 2, 3, 4, 5, 8, 20)] + [(n, 120.0) for n in (1, 2, 3, 4)],
)
def test_selection_takes_two_to_five_cycles(n_candidates: int, target_x: float) -> None:
    """A consistently detected apple at the expected point is selected in 2-5 cycles however
    many distractors there are (the paper's requirement for T); so is one far from the
    expected point among a few candidates."""
    matrix = DecisionMatrix(640, 480)
    matrix.reset(Expectation(320.0, 240.0, 40.0))
    target = Circle(target_x, 240.0, 40.0)
    distractors = [
        Circle(60.0 + 70 * k, 60.0 + 25 * (k % 3), 35.0) for k in range(n_candidates - 1)
    ]
    cycles = None
    for cycle in range(1, 8):
        selection = matrix.update([*distractors, target])
        if selection is not None:
            cycles = cycle
            assert selection.candidate == target
            break
    assert cycles is not None and 2 <= cycles <= 5


def test_expected_point_wins_over_a_neighbour_seen_more_often() -> None:
    """The apple at the expected point, missed by the detector in one frame of three, is still
    chosen over a neighbour detected in every frame."""
    matrix = DecisionMatrix(640, 480)
    matrix.reset(Expectation(320.0, 240.0, 48.0))
    target, neighbour = Circle(318.0, 244.0, 48.0), Circle(425.0, 237.0, 49.0)
    others = [Circle(204.0, 235.0, 46.0), Circle(261.0, 388.0, 46.0)]
    for cycle in range(1, 9):
        seen = [neighbour, *others] if cycle % 3 == 0 else [target, neighbour, *others]
        selection = matrix.update(seen)
        if selection is not None:
            assert selection.candidate == target
            return
    raise AssertionError("no selection in 8 cycles")


def test_a_highlight_inside_the_expected_apple_does_not_win() -> None:
    """bottom-up seed 9's first frames: the expected apple and, inside its disc, its specular
    highlight detected as a small circle. The highlight's narrow kernel pulls D's peak nearer
    to itself than to the apple's centre, but both discs hold the peak and the apple ranks
    first by c_s, so the apple is selected."""
    matrix = DecisionMatrix(640, 480)
    matrix.reset(Expectation(320.0, 240.0, 57.0))
    apple, highlight = Circle(321.0, 241.0, 56.0), Circle(298.0, 270.0, 21.0)
    others = [Circle(153.0, 364.0, 48.0), Circle(415.0, 393.0, 51.0)]
    for _ in range(5):
        selection = matrix.update([apple, highlight, *others])
        if selection is not None:
            break
    assert selection is not None and selection.candidate == apple
    peak_x, peak_y = selection.peak_x_px, selection.peak_y_px
    to_highlight = np.hypot(peak_x - highlight.x_px, peak_y - highlight.y_px)
    assert to_highlight < np.hypot(peak_x - apple.x_px, peak_y - apple.y_px)
    assert to_highlight <= highlight.r_px


def test_no_selection_when_the_peak_apple_is_missing_this_cycle() -> None:
    matrix = DecisionMatrix(640, 480)
    matrix.reset(Expectation(320.0, 240.0, 40.0))
    target, other = Circle(320.0, 240.0, 40.0), Circle(500.0, 300.0, 40.0)
    matrix.reinforce(target.x_px, target.y_px, target.r_px, decay=1.0)
    matrix.reinforce(target.x_px, target.y_px, target.r_px, decay=1.0)
    # D peaks at the target (2.25 > T) but this frame only saw the other apple (1.0)
    assert matrix.update([other]) is None
    assert matrix.update([target, other]).candidate == target


def test_reinforce_fades_old_evidence() -> None:
    matrix = DecisionMatrix(640, 480, DecisionConfig(downsample=1, prior_amplitude=0.25))
    matrix.reset(Expectation(320.0, 240.0, 40.0))
    matrix.reinforce(100.0, 100.0, 20.0, decay=0.5)
    assert matrix.values[240, 320] == pytest.approx(0.125)
    assert matrix.values[100, 100] == pytest.approx(1.0, abs=1e-6)


def test_display_shows_the_peak_over_the_threshold_where_it_is() -> None:
    """The operator's view of D: the prior's peak, worked out by hand as prior_amplitude / T,
    in the 8 px cell that holds the expected point; and a cell reaches 1 in the cycle the
    selection happens, not before."""
    config = DecisionConfig(downsample=1, prior_amplitude=0.25)
    matrix = DecisionMatrix(640, 480, config)
    matrix.reset(Expectation(100.0, 200.0, 20.0))
    shown = matrix.display(8)
    assert shown.shape == (60, 80) and not shown.flags.writeable
    assert np.unravel_index(int(np.argmax(shown)), shown.shape) == (200 // 8, 100 // 8)
    assert shown.max() == pytest.approx(0.25 / config.threshold, rel=1e-6)
    target = Circle(100.0, 200.0, 20.0)
    for _ in range(8):
        selection = matrix.update([target])
        assert (matrix.display(8).max() > 1.0) == (selection is not None)
        if selection is not None:
            break
    assert selection is not None


def test_display_covers_an_image_whose_size_is_not_a_multiple_of_the_cell() -> None:
    matrix = DecisionMatrix(642, 481, DecisionConfig(downsample=2))
    matrix.reset(Expectation(641.0, 480.0, 10.0))
    shown = matrix.display(8)
    assert shown.shape == (61, 81)
    assert np.unravel_index(int(np.argmax(shown)), shown.shape) == (60, 80)
