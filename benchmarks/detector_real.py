"""Benchmark the apple candidate detector on real orchard photographs with circle ground truth.

    .venv/bin/python benchmarks/detector_real.py --data /work/shared/data/real-apples

Scores `detect_candidates` and `plain_hough_baseline` on each dataset folder (fuji_sfm,
acfr_samples) with the dataset README's rule: a detection matches a ground-truth circle when the
centre distance is < 0.5 r_gt and |r - r_gt| < 0.35 r_gt, one-to-one, greedy by centre distance;
apples cut by the image border are don't-care (a detection matched to one counts neither way).
Prints a table, writes JSON (precision, recall, F1, mean centre and radius errors in px, median
ms per image) and a picture of a few images with ground truth and detections. The detector's
errors are broken down: each missed apple by the stage after which no circle matched it
(`detection_stages`), each false detection by where it lies (inside a missed apple, i.e. a
visible fragment, inside a found one, beside one, or on the background). OpenCV runs on one
thread by default, so the timings are single-core. A last row times the detector on 640 x 480
frames (the Xtion's colour stream) with the radius range of the paper's working distances.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import statistics
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
from rich.console import Console
from rich.progress import track
from rich.table import Table

from server.bench_render import machine_info
from server.engine.camera import CameraIntrinsics
from server.engine.detector import (
    Candidate,
    DetectionStages,
    DetectorConfig,
    detect_candidates,
    detection_stages,
    plain_hough_baseline,
    warm_chroma_of,
)

DATASETS = ("fuji_sfm", "acfr_samples")
CENTRE_TOLERANCE = 0.5
"""A match needs centre distance < 0.5 r_gt (the dataset README's rule)."""
RADIUS_TOLERANCE = 0.35
"""A match needs |r - r_gt| < 0.35 r_gt."""
SERVO_DISTANCES_M = (0.2, 1.0)
"""Camera-to-apple distances (m) of the 640 x 480 timing row: from the inspection pose (0.2 m)
to twice the paper's 0.5 m start distance."""
RESULTS_DIR = Path(__file__).resolve().parent / "results"

Method = Callable[[np.ndarray, DetectorConfig], list[Candidate]]


@dataclass(frozen=True)
class GroundTruth:
    """One annotated apple (px); border apples are don't-care."""

    x_px: float
    y_px: float
    r_px: float
    touches_border: bool


@dataclass
class Tally:
    """Match counts and errors of one method on one dataset."""

    true_positives: int = 0
    false_positives: int = 0
    false_negatives: int = 0
    centre_errors_px: list[float] = field(default_factory=list)
    radius_errors_px: list[float] = field(default_factory=list)
    ms_per_image: list[float] = field(default_factory=list)
    per_image: dict[str, dict[str, int]] = field(default_factory=dict)
    missed_at: Counter[str] = field(default_factory=Counter)
    """Missed apples by the detector stage that lost them (see `miss_stage`)."""
    false_kinds: Counter[str] = field(default_factory=Counter)
    """False detections by where they lie (see `false_detection_kind`)."""

    def summary(self) -> dict[str, object]:
        """Precision, recall, F1, mean errors (px; None without matches), median ms, counts."""
        tp, fp, fn = self.true_positives, self.false_positives, self.false_negatives
        precision = tp / (tp + fp) if tp + fp else 0.0
        recall = tp / (tp + fn) if tp + fn else 0.0
        f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
        return {
            "images": len(self.ms_per_image),
            "true_positives": tp,
            "false_positives": fp,
            "false_negatives": fn,
            "precision": precision,
            "recall": recall,
            "f1": f1,
            "mean_centre_error_px": _mean(self.centre_errors_px),
            "mean_radius_error_px": _mean(self.radius_errors_px),
            "median_ms_per_image": statistics.median(self.ms_per_image),
            "missed_apples_by_stage": dict(self.missed_at),
            "false_detections_by_kind": dict(self.false_kinds),
            "per_image": self.per_image,
        }


def _mean(values: list[float]) -> float | None:
    """Mean, or None (JSON null) when there is nothing to average."""
    return float(np.mean(values)) if values else None


def _px(value: float | None) -> str:
    return "-" if value is None else f"{value:.2f}"


def detector(image: np.ndarray, config: DetectorConfig) -> list[Candidate]:
    """The adaptive Hough detector with the image's default radius range."""
    return detect_candidates(image, config)


def baseline(image: np.ndarray, config: DetectorConfig) -> list[Candidate]:
    """Plain cv2.HoughCircles on grey, searched over the same radius range."""
    return plain_hough_baseline(image, config.min_radius_px, config.max_radius_px)


METHODS: dict[str, Method] = {"detector": detector, "plain_hough_baseline": baseline}


def load_ground_truth(dataset_dir: Path) -> dict[str, list[GroundTruth]]:
    """Circles per image name, from the dataset's circles.csv."""
    circles: dict[str, list[GroundTruth]] = {}
    with (dataset_dir / "circles.csv").open(newline="") as file:
        for row in csv.DictReader(file):
            circles.setdefault(row["image"], []).append(
                GroundTruth(
                    float(row["cx"]),
                    float(row["cy"]),
                    float(row["r"]),
                    row["touches_border"].strip() == "1",
                )
            )
    return circles


def _within_tolerance(distance_px, radius_error_px, truth: GroundTruth):
    """The dataset README's matching rule for one truth: centre distance < CENTRE_TOLERANCE r_gt
    and |r - r_gt| < RADIUS_TOLERANCE r_gt (px; floats or arrays)."""
    return (distance_px < CENTRE_TOLERANCE * truth.r_px) & (
        radius_error_px < RADIUS_TOLERANCE * truth.r_px
    )


def match(detections: list[Candidate], truths: list[GroundTruth]) -> list[tuple[int, int, float]]:
    """One-to-one matches (detection index, truth index, centre distance px), greedy by
    distance among the pairs within the centre and radius tolerances."""
    pairs = []
    for i, d in enumerate(detections):
        for j, g in enumerate(truths):
            distance = math.hypot(d.x_px - g.x_px, d.y_px - g.y_px)
            if _within_tolerance(distance, abs(d.r_px - g.r_px), g):
                pairs.append((distance, i, j))
    used_detections: set[int] = set()
    used_truths: set[int] = set()
    matches = []
    for distance, i, j in sorted(pairs):
        if i not in used_detections and j not in used_truths:
            used_detections.add(i)
            used_truths.add(j)
            matches.append((i, j, distance))
    return matches


def score_image(
    tally: Tally, name: str, detections: list[Candidate], truths: list[GroundTruth]
) -> list[tuple[int, int, float]]:
    """Add one image's outcome to the tally; returns the matches for drawing."""
    matches = match(detections, truths)
    true_positives = 0
    for i, j, distance in matches:
        if truths[j].touches_border:
            continue
        true_positives += 1
        tally.centre_errors_px.append(distance)
        tally.radius_errors_px.append(abs(detections[i].r_px - truths[j].r_px))
    matched_truths = {j for _, j, _ in matches}
    counts = {
        "true_positives": true_positives,
        "false_positives": len(detections) - len(matches),
        "false_negatives": sum(
            1 for j, g in enumerate(truths) if not g.touches_border and j not in matched_truths
        ),
    }
    tally.true_positives += counts["true_positives"]
    tally.false_positives += counts["false_positives"]
    tally.false_negatives += counts["false_negatives"]
    tally.per_image[name] = counts
    return matches


def _any_matches(circles_px: np.ndarray, truth: GroundTruth) -> bool:
    """Whether any circle (N x 3 px) is within the matching tolerances of the truth."""
    distance = np.hypot(circles_px[:, 0] - truth.x_px, circles_px[:, 1] - truth.y_px)
    radius_error = np.abs(circles_px[:, 2] - truth.r_px)
    return bool(_within_tolerance(distance, radius_error, truth).any())


def miss_stage(stages: DetectionStages, truth: GroundTruth) -> str:
    """The first detector stage after which no circle matched a missed apple."""
    if not _any_matches(stages.hough_px, truth):
        return "no Hough circle"
    if not _any_matches(stages.prefiltered_px, truth):
        return "not refined (prefilter)"
    if not _any_matches(stages.refined_px, truth):
        return "moved away by refinement"
    if not _any_matches(stages.refined_px[stages.accepted], truth):
        return "rejected on evidence"
    return "suppressed by an overlapping circle"


def false_detection_kind(detection: Candidate, truths: list[GroundTruth], found: set[int]) -> str:
    """Where a false detection lies: inside an annotated apple (its centre within the apple's
    radius; then usually a visible fragment of a leaf-covered apple), beside one (within 1.5
    radii), or on the background. ``found`` holds the indices of the truths that were matched."""
    nearest, relative = None, math.inf
    for j, truth in enumerate(truths):
        distance = math.hypot(detection.x_px - truth.x_px, detection.y_px - truth.y_px)
        if distance / truth.r_px < relative:
            nearest, relative = j, distance / truth.r_px
    if nearest is None or relative >= 1.5:
        return "background"
    if relative >= 1.0:
        return "beside an apple"
    if truths[nearest].touches_border:
        return "inside a border apple"
    return "inside a found apple" if nearest in found else "inside a missed apple"


def tally_errors(
    tally: Tally,
    stages: DetectionStages | None,
    detections: list[Candidate],
    truths: list[GroundTruth],
    matches: list[tuple[int, int, float]],
) -> None:
    """Count the image's missed apples by stage (when the stages are known) and its false
    detections by kind."""
    matched_detections = {i for i, _, _ in matches}
    found = {j for _, j, _ in matches}
    for i, detection in enumerate(detections):
        if i not in matched_detections:
            tally.false_kinds[false_detection_kind(detection, truths, found)] += 1
    if stages is None:
        return
    for j, truth in enumerate(truths):
        if j not in found and not truth.touches_border:
            tally.missed_at[miss_stage(stages, truth)] += 1


SEPARABILITY_SAMPLES = 3000
"""Apple and background pixels drawn per image for the colour separability."""
LAB_BINS = (32, 32, 8)
"""Histogram bins of a*, b* and L* (8-bit Lab) for the learned colour classifier."""


def _auc(positive: np.ndarray, negative: np.ndarray) -> float:
    """Area under the ROC curve: the probability that a random apple pixel scores above a
    random background pixel (Mann-Whitney U over the pooled ranks)."""
    pooled = np.concatenate([positive, negative])
    ranks = np.empty(len(pooled))
    ranks[pooled.argsort(kind="stable")] = np.arange(len(pooled))
    u = ranks[: len(positive)].sum() - len(positive) * (len(positive) - 1) / 2
    return float(u / (len(positive) * len(negative)))


def _sample_pixels(
    image: np.ndarray, truths: list[GroundTruth], rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray] | None:
    """8-bit Lab values of random apple pixels (inside 0.8 r of an annotated apple) and
    background pixels (beyond 1.1 r of every apple), SEPARABILITY_SAMPLES of each; None if the
    image has no pixel of one kind."""
    height, width = image.shape[:2]
    apple = np.zeros((height, width), np.uint8)
    background = np.full((height, width), 255, np.uint8)
    for truth in truths:
        centre = (round(truth.x_px), round(truth.y_px))
        cv2.circle(apple, centre, round(0.8 * truth.r_px), 255, -1)
        cv2.circle(background, centre, round(1.1 * truth.r_px), 0, -1)
    lab = cv2.cvtColor(image, cv2.COLOR_BGR2LAB).reshape(-1, 3)
    pools = [np.flatnonzero(mask.ravel()) for mask in (apple, background)]
    if not all(len(pool) for pool in pools):
        return None
    picked = [rng.choice(pool, SEPARABILITY_SAMPLES) for pool in pools]
    return lab[picked[0]], lab[picked[1]]


def _lab_histogram(lab: np.ndarray) -> np.ndarray:
    """Counts of 8-bit Lab pixels (N x 3) in LAB_BINS bins of (a*, b*, L*)."""
    bins = [np.linspace(0, 256, n + 1) for n in LAB_BINS]
    histogram, _ = np.histogramdd(lab[:, [1, 2, 0]].astype(np.float64), bins=bins)
    return histogram


def _lab_bin(lab: np.ndarray) -> tuple[np.ndarray, ...]:
    """Index of each 8-bit Lab pixel's (N x 3) `_lab_histogram` bin."""
    return tuple(
        lab[:, channel] // (256 // n) for channel, n in zip((1, 2, 0), LAB_BINS, strict=True)
    )


def colour_separability(drawn: list[Drawn], seed: int = 0) -> dict[str, float]:
    """How well colour alone tells apple pixels from background pixels (median per-image AUC):
    the warm chroma the detector works on, and a Lab histogram classifier (likelihood ratio of
    apple to background colour) trained on the other images (leave one image out). If the
    learned classifier does no better than the fixed axis, no per-pixel colour rule will, and
    the detector's remaining errors need a cue beyond colour. Apple discs include the leaves
    over them, so neither reaches 1. ``drawn`` holds the dataset's images already read."""
    rng = np.random.default_rng(seed)
    samples = []
    for entry in drawn:
        pixels = _sample_pixels(entry.image, entry.truths, rng)
        if pixels is not None:
            samples.append(pixels)
    histograms = [(_lab_histogram(a), _lab_histogram(b)) for a, b in samples]
    apple_total = sum(h[0] for h in histograms)
    background_total = sum(h[1] for h in histograms)
    warm, learned = [], []
    for (apple, background), (apple_h, background_h) in zip(samples, histograms, strict=True):
        apple_rest = apple_total - apple_h
        background_rest = background_total - background_h
        apple_rest = apple_rest / apple_rest.sum()
        background_rest = background_rest / background_rest.sum()
        ratio = apple_rest / (apple_rest + background_rest + 1e-12)
        learned.append(_auc(ratio[_lab_bin(apple)], ratio[_lab_bin(background)]))
        warm.append(_auc(*(_warm_chroma_of_lab(lab) for lab in (apple, background))))
    return {
        "images": len(samples),
        "warm_chroma_auc": float(np.median(warm)),
        "learned_lab_histogram_auc": float(np.median(learned)),
    }


def _warm_chroma_of_lab(lab: np.ndarray) -> np.ndarray:
    """The detector's warm chroma of 8-bit Lab pixels (N x 3)."""
    return warm_chroma_of(
        lab[:, 1].astype(np.float32) - 128.0, lab[:, 2].astype(np.float32) - 128.0
    )


def timed(method: Method, image: np.ndarray, config: DetectorConfig) -> tuple[list, float]:
    """The method's detections and its wall time (ms)."""
    start = time.perf_counter()
    detections = method(image, config)
    return detections, (time.perf_counter() - start) * 1000.0


@dataclass
class Drawn:
    """What the picture shows of one image."""

    name: str
    image: np.ndarray
    truths: list[GroundTruth]
    detections: list[Candidate]
    matches: list[tuple[int, int, float]]


def evaluate_dataset(dataset_dir: Path, console: Console) -> tuple[dict[str, dict], list[Drawn]]:
    """Both methods on every annotated image of one dataset folder: summaries per method and
    the detector's outcome per image for the picture."""
    truths_by_image = load_ground_truth(dataset_dir)
    tallies = {name: Tally() for name in METHODS}
    drawn: list[Drawn] = []
    for image_name in track(
        sorted(truths_by_image), description=f"{dataset_dir.name:>14}", console=console
    ):
        image = cv2.imread(str(dataset_dir / "images" / image_name), cv2.IMREAD_COLOR)
        if image is None:
            raise SystemExit(f"cannot read {dataset_dir / 'images' / image_name}")
        config = DetectorConfig.for_image(image.shape[1], image.shape[0])
        truths = truths_by_image[image_name]
        for method_name, method in METHODS.items():
            detections, ms = timed(method, image, config)
            tallies[method_name].ms_per_image.append(ms)
            matches = score_image(tallies[method_name], image_name, detections, truths)
            stages = detection_stages(image, config) if method_name == "detector" else None
            tally_errors(tallies[method_name], stages, detections, truths, matches)
            if method_name == "detector":
                drawn.append(Drawn(image_name, image, truths, detections, matches))
    return {name: tally.summary() for name, tally in tallies.items()}, drawn


def to_servo_frame(image: np.ndarray, camera: CameraIntrinsics) -> np.ndarray:
    """The largest centred crop with the camera's aspect ratio, resized to its frame size."""
    height, width = image.shape[:2]
    aspect = camera.width_px / camera.height_px
    crop_w, crop_h = min(width, round(height * aspect)), min(height, round(width / aspect))
    top, left = (height - crop_h) // 2, (width - crop_w) // 2
    crop = image[top : top + crop_h, left : left + crop_w]
    size = (camera.width_px, camera.height_px)
    return cv2.resize(crop, size, interpolation=cv2.INTER_AREA)


def time_servo_frames(frames: list[np.ndarray], repeats: int) -> dict[str, float]:
    """Median ms of one full-image candidate search on 640 x 480 frames, Xtion radius range."""
    camera = CameraIntrinsics()
    config = DetectorConfig.for_camera(camera.fx_px, *SERVO_DISTANCES_M)
    times = []
    for frame in frames:
        servo_frame = to_servo_frame(frame, camera)
        for _ in range(repeats):
            times.append(timed(detector, servo_frame, config)[1])
    return {
        "frames": len(frames),
        "repeats": repeats,
        "min_radius_px": config.min_radius_px,
        "max_radius_px": config.max_radius_px,
        "median_ms": statistics.median(times),
        "max_ms": max(times),
    }


def draw_tile(entry: Drawn, tile_px: int) -> np.ndarray:
    """Ground truth (cyan, border apples grey), matched detections (green), unmatched (red)."""
    image = entry.image.copy()
    thickness = max(1, round(max(image.shape[:2]) / 300))
    for g in entry.truths:
        colour = (160, 160, 160) if g.touches_border else (255, 255, 0)
        cv2.circle(image, (round(g.x_px), round(g.y_px)), round(g.r_px), colour, thickness)
    matched = {i for i, _, _ in entry.matches}
    for i, d in enumerate(entry.detections):
        colour = (0, 220, 0) if i in matched else (0, 0, 255)
        centre = (round(d.x_px), round(d.y_px))
        cv2.circle(image, centre, round(d.r_px), colour, thickness)
        cv2.drawMarker(image, centre, colour, cv2.MARKER_CROSS, 4 * thickness, thickness)
    scale = tile_px / max(image.shape[:2])
    image = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    tile = np.zeros((tile_px, tile_px, 3), np.uint8)
    tile[: image.shape[0], : image.shape[1]] = image
    cv2.putText(tile, entry.name, (6, tile_px - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255,) * 3, 1)
    return tile


def write_picture(drawn: list[Drawn], path: Path, columns: int = 3, tile_px: int = 420) -> None:
    """A grid of tiles under a one-line legend, as PNG."""
    tiles = [draw_tile(entry, tile_px) for entry in drawn]
    while len(tiles) % columns:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.hstack(tiles[i : i + columns]) for i in range(0, len(tiles), columns)]
    legend = np.zeros((28, rows[0].shape[1], 3), np.uint8)
    cv2.putText(
        legend,
        "cyan: ground truth   grey: border (don't care)   green: matched detection   red: false",
        (6, 19),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.5,
        (255, 255, 255),
        1,
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.vstack([legend, *rows]))


def pick_for_picture(drawn: list[Drawn], count: int) -> list[Drawn]:
    """Evenly spaced images of one dataset (deterministic)."""
    if len(drawn) <= count:
        return drawn
    step = len(drawn) / count
    return [drawn[int(i * step)] for i in range(count)]


def print_table(console: Console, results: dict[str, dict[str, dict]]) -> None:
    """One row per dataset and method."""
    table = Table(title="Apple candidates on real orchard photographs")
    for heading in ("dataset", "method", "P", "R", "F1", "centre px", "radius px", "ms/img"):
        table.add_column(heading, justify="left" if heading in ("dataset", "method") else "right")
    for dataset, methods in results.items():
        for method, m in methods.items():
            table.add_row(
                dataset,
                method,
                f"{m['precision']:.3f}",
                f"{m['recall']:.3f}",
                f"{m['f1']:.3f}",
                _px(m["mean_centre_error_px"]),
                _px(m["mean_radius_error_px"]),
                f"{m['median_ms_per_image']:.1f}",
            )
    console.print(table)
    for dataset, methods in results.items():
        m = methods["detector"]
        missed = ", ".join(f"{n} {k}" for k, n in m["missed_apples_by_stage"].items())
        false = ", ".join(f"{n} {k}" for k, n in m["false_detections_by_kind"].items())
        console.print(f"{dataset} detector, missed apples: {missed or 'none'}")
        console.print(f"{dataset} detector, false detections: {false or 'none'}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True, help="the real-apples folder")
    parser.add_argument("--json-out", type=Path, default=RESULTS_DIR / "detector_real.json")
    parser.add_argument("--png-out", type=Path, default=RESULTS_DIR / "detector_real.png")
    parser.add_argument("--threads", type=int, default=1, help="OpenCV threads (default 1)")
    parser.add_argument("--servo-repeats", type=int, default=3, help="runs per 640x480 frame")
    args = parser.parse_args(argv)
    cv2.setNumThreads(args.threads)
    console = Console(width=110)
    present = [name for name in DATASETS if (args.data / name / "circles.csv").is_file()]
    if not present:
        raise SystemExit(f"no dataset folder with circles.csv under {args.data}")
    results: dict[str, dict[str, dict]] = {}
    picture: list[Drawn] = []
    frames: list[np.ndarray] = []
    separability: dict[str, dict[str, float]] = {}
    for name in present:
        results[name], drawn = evaluate_dataset(args.data / name, console)
        separability[name] = colour_separability(drawn)
        picture += pick_for_picture(drawn, 4 if name == "fuji_sfm" else 2)
        frames += [entry.image for entry in drawn] if name == "fuji_sfm" else []
    print_table(console, results)
    for name, figures in separability.items():
        console.print(
            f"{name} colour separability (median AUC per image): warm chroma "
            f"{figures['warm_chroma_auc']:.3f}, Lab histogram learned on the other images "
            f"{figures['learned_lab_histogram_auc']:.3f}"
        )
    servo = time_servo_frames(frames, args.servo_repeats) if frames else None
    if servo:
        console.print(
            f"640x480 frame, radii {servo['min_radius_px']:.1f}-{servo['max_radius_px']:.1f} px: "
            f"median {servo['median_ms']:.1f} ms, max {servo['max_ms']:.1f} ms "
            f"({args.threads} OpenCV thread(s))"
        )
    report = {
        "data": str(args.data),
        "scoring": {"centre_tolerance": CENTRE_TOLERANCE, "radius_tolerance": RADIUS_TOLERANCE},
        "detector_config": "DetectorConfig.for_image(width, height)",
        "example_config_1024px": asdict(DetectorConfig.for_image(1024, 1024)),
        "opencv_threads": args.threads,
        "machine": machine_info(),
        "results": results,
        "servo_frame_640x480": servo,
        "colour_separability": separability,
    }
    args.json_out.parent.mkdir(parents=True, exist_ok=True)
    args.json_out.write_text(json.dumps(report, indent=2) + "\n")
    write_picture(picture, args.png_out)
    console.print(f"wrote {args.json_out} and {args.png_out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
