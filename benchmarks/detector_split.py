"""Score the apple detector on a development split and held-out splits of the real photographs.

    .venv/bin/python benchmarks/detector_split.py --data ../shared/data/real-apples

A change to the detector is chosen on the development split only (fuji_sfm, even-indexed images
in name order) and reported on the held-out splits (fuji_sfm odd-indexed, acfr_samples); fuji_sfm
as a whole is the figure `detector_real.py` prints. Scoring is `detector_real.py`'s (the dataset
README's rule, border apples don't-care). Without the plain Hough baseline this takes seconds, not
minutes.

Two figures tell a real change from noise:
- a bootstrap interval of F1 over images (90 %): with 100-150 apples a split, F1 moves by a few
  hundredths when a handful of apples flip, so a difference inside the interval is not evidence;
- the matched circles' centre errors split by radius: a matched circle smaller than 0.9 of the
  apple is usually fitted to a visible fragment (a leaf over the apple, or its pale sunlit side),
  and its centre error says how far the fragment's centre is from the apple's.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from detector_real import (
    GroundTruth,
    Tally,
    load_ground_truth,
    score_image,
    tally_errors,
)

from server.engine.detector import DetectorConfig, detection_stages

BOOTSTRAP_SAMPLES = 2000
"""Resamples of the images for the F1 interval (enough for stable 5 and 95 % quantiles)."""

SMALL_MATCH = 0.9
"""Matched circles with a radius below this fraction of the apple's count as fragments."""


@dataclass(frozen=True)
class Split:
    """Images of one dataset folder scored together."""

    label: str
    folder: Path
    names: list[str]
    truths: dict[str, list[GroundTruth]]


def splits(data: Path) -> list[Split]:
    """Development (fuji even), held-out (fuji odd, acfr) and fuji as a whole, where present."""
    found: list[Split] = []
    fuji = data / "fuji_sfm"
    if (fuji / "circles.csv").is_file():
        truths = load_ground_truth(fuji)
        names = sorted(truths)
        found.append(Split("fuji dev (even)", fuji, names[0::2], truths))
        found.append(Split("fuji held-out (odd)", fuji, names[1::2], truths))
    acfr = data / "acfr_samples"
    if (acfr / "circles.csv").is_file():
        truths = load_ground_truth(acfr)
        found.append(Split("acfr held-out", acfr, sorted(truths), truths))
    if (fuji / "circles.csv").is_file():
        truths = load_ground_truth(fuji)
        found.append(Split("fuji all", fuji, sorted(truths), truths))
    return found


def f1_interval(per_image: dict[str, dict[str, int]], seed: int = 0) -> tuple[float, float]:
    """5 and 95 % quantiles of F1 over bootstrap resamples of the images."""
    counts = np.array(
        [
            [c["true_positives"], c["false_positives"], c["false_negatives"]]
            for c in per_image.values()
        ]
    )
    rng = np.random.default_rng(seed)
    picks = rng.integers(0, len(counts), (BOOTSTRAP_SAMPLES, len(counts)))
    tp, fp, fn = counts[picks].sum(axis=1).T
    f1 = np.where(tp > 0, 2 * tp / np.maximum(2 * tp + fp + fn, 1), 0.0)
    low, high = np.quantile(f1, [0.05, 0.95])
    return float(low), float(high)


def score_split(split: Split) -> dict[str, object]:
    """The detector's figures on one split, with the matched circles' size diagnostics."""
    tally = Tally()
    radius_ratios: list[float] = []
    for name in split.names:
        image = cv2.imread(str(split.folder / "images" / name), cv2.IMREAD_COLOR)
        stages = detection_stages(image, DetectorConfig.for_image(image.shape[1], image.shape[0]))
        tally.ms_per_image.append(0.0)
        truths = split.truths[name]
        matches = score_image(tally, name, stages.candidates, truths)
        tally_errors(tally, stages, stages.candidates, truths, matches)
        radius_ratios += [
            stages.candidates[i].r_px / truths[j].r_px
            for i, j, _ in matches
            if not truths[j].touches_border
        ]
    summary = tally.summary()
    errors, ratios = np.array(tally.centre_errors_px), np.array(radius_ratios)
    small = ratios < SMALL_MATCH
    summary.pop("median_ms_per_image")
    summary["f1_interval_90"] = f1_interval(summary.pop("per_image"))
    summary["median_centre_error_px"] = float(np.median(errors)) if len(errors) else None
    summary["median_radius_ratio"] = float(np.median(ratios)) if len(ratios) else None
    summary["small_matches"] = int(small.sum())
    summary["centre_error_small_px"] = float(errors[small].mean()) if small.any() else None
    summary["centre_error_rest_px"] = float(errors[~small].mean()) if (~small).any() else None
    return summary


def _px(value: object) -> str:
    return "-" if value is None else f"{value:.1f}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True, help="the real-apples folder")
    parser.add_argument("--json-out", type=Path, help="write the figures as JSON here")
    args = parser.parse_args(argv)
    cv2.setNumThreads(1)
    found = splits(args.data)
    if not found:
        raise SystemExit(f"no dataset folder with circles.csv under {args.data}")
    results: dict[str, dict[str, object]] = {}
    for split in found:
        s = results[split.label] = score_split(split)
        low, high = s["f1_interval_90"]
        print(
            f"{split.label:20s} P {s['precision']:.3f} R {s['recall']:.3f} F1 {s['f1']:.3f} "
            f"(90 % {low:.2f}-{high:.2f})  centre px mean {_px(s['mean_centre_error_px'])} "
            f"median {_px(s['median_centre_error_px'])}; "
            f"{s['small_matches']} of {s['true_positives']} matches < {SMALL_MATCH} r "
            f"(centre {_px(s['centre_error_small_px'])} px, rest {_px(s['centre_error_rest_px'])})"
        )
        print(f"{'':20s} missed: {s['missed_apples_by_stage']}")
        print(f"{'':20s} false: {s['false_detections_by_kind']}")
    if args.json_out:
        args.json_out.write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
