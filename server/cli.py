"""The ``orchard-servo`` command line: one subcommand per task, each with its own --help."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path

SCENARIO_HELP = "built-in scenario name or path to a TOML file"
SET_HELP = "override a scenario value, e.g. --set wind.mean_speed_kmh=20 (repeatable)"


def _kinematics():
    from server.engine.kinematics import MicoKinematics
    from server.hardware.mico_description import urdf_xml

    return MicoKinematics(urdf_xml())


def _load_world(args: argparse.Namespace):
    from server.scenario import load_world

    return load_world(args.scenario, _kinematics(), args.set)


def _cmd_urdf(args: argparse.Namespace) -> int:
    from server.hardware.mico_description import urdf_path

    path = urdf_path(regenerate=args.regenerate)
    print(path if args.print_path else path.read_text())
    return 0


def _cmd_scenarios(_args: argparse.Namespace) -> int:
    from server.scenario import builtin_names, load_scenario

    for name in builtin_names():
        scenario, _ = load_scenario(name)
        print(f"{name:20s} {scenario.description}")
    return 0


def _cmd_sim_snapshot(args: argparse.Namespace) -> int:
    import cv2

    from server.clock import ManualClock
    from server.hardware.simulation import build_rig
    from server.visualise import draw_truth

    world = _load_world(args)
    rig = build_rig(world, _kinematics(), ManualClock(args.time))
    frame = rig.camera.render_at(args.time, rig.camera_pose())
    image = (
        draw_truth(frame.image_bgr, frame.truth, world.target_id) if args.truth else frame.image_bgr
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(args.out), image):
        raise SystemExit(f"could not write {args.out}")
    target = frame.truth.apple(world.target_id)
    print(
        f"wrote {args.out} ({world.scenario.name}, t = {args.time:.2f} s, target "
        f"visible fraction {target.visible_fraction:.2f})"
    )
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from server.bench_render import run_render_benchmark
    from server.clock import ManualClock
    from server.hardware.simulation import build_rig

    world = _load_world(args)
    rig = build_rig(world, _kinematics(), ManualClock())
    result = run_render_benchmark(
        world.scene,
        rig.camera_pose(),
        world.intrinsics,
        n_frames=args.frames,
        progress=not args.json,
    )
    result["scenario"] = world.scenario.name
    result["camera_fps"] = world.scenario.camera.fps
    result["realtime_factor"] = result["fps"] / world.scenario.camera.fps
    text = json.dumps(result, indent=2)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    if args.json:
        print(text)
    else:
        print(
            f"render {result['width']}x{result['height']}, {result['n_apples']} apples, "
            f"{result['n_leaves']} leaves: {result['fps']:.1f} frames/s, "
            f"p50 {result['ms_per_frame_p50']:.2f} ms, p99 {result['ms_per_frame_p99']:.2f} ms, "
            f"{result['realtime_factor']:.1f}x the camera's {result['camera_fps']:.0f} frames/s"
        )
    return 0


def _cmd_sim(args: argparse.Namespace) -> int:
    """Run the simulated arm and camera in real time, headless, writing frames to a folder."""
    import cv2

    from server.clock import WallClock
    from server.hardware.simulation import build_rig

    world = _load_world(args)
    rig = build_rig(world, _kinematics(), WallClock())
    args.out.mkdir(parents=True, exist_ok=True)
    latest = args.out / "latest.jpg"
    print(f"simulating {world.scenario.name!r} in real time; frames go to {latest.resolve()}")
    print(f"(one frame in {args.keep_every} also kept as frame_NNNNNN.jpg; Ctrl-C to stop)")
    deadline = time.monotonic() + args.duration if args.duration else None
    written = 0
    stop_requested = threading.Event()
    signal.signal(signal.SIGTERM, lambda _signum, _frame: stop_requested.set())
    try:
        while not stop_requested.is_set() and (deadline is None or time.monotonic() < deadline):
            frame = rig.camera.read()
            if frame is None:
                time.sleep(0.002)
                continue
            partial = args.out / "latest.tmp.jpg"
            cv2.imwrite(str(partial), frame.image_bgr)
            partial.replace(latest)
            if frame.seq % args.keep_every == 0:
                cv2.imwrite(str(args.out / f"frame_{frame.seq:06d}.jpg"), frame.image_bgr)
            written += 1
    except KeyboardInterrupt:
        print()
    finally:
        rig.arm.stop()
    print(f"stopped after {written} frames ({rig.camera.frames_dropped} dropped); arm stopped")
    return 0


def _cmd_detect(args: argparse.Namespace) -> int:
    """Candidates of the adaptive Hough detector in photographs, in pixels."""
    import cv2

    from server.engine.detector import DetectorConfig, detect_candidates

    results: dict[str, list[list[float]]] = {}
    failures = 0
    for path in args.images:
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            print(f"orchard-servo detect: cannot read {path} as an image", file=sys.stderr)
            failures += 1
            continue
        config = DetectorConfig.for_image(image.shape[1], image.shape[0])
        results[path.name] = [
            [round(c.x_px, 2), round(c.y_px, 2), round(c.r_px, 2), round(c.score, 3)]
            for c in detect_candidates(image, config)
        ]
    if args.json:
        print(json.dumps(results))
    else:
        for name, candidates in results.items():
            print(f"{name}: {len(candidates)} candidates")
            for x, y, r, score in candidates:
                print(f"  ({x:7.1f}, {y:7.1f}) r {r:5.1f} px  score {score:.2f}")
    return 1 if failures else 0


def _cmd_track(args: argparse.Namespace) -> int:
    """Detector and tracker alone along a scripted approach, scored against ground truth."""
    from server.scenario import load_world
    from server.track_run import ApproachScript, run_tracking

    overrides = [*args.set, *([f"seed={args.seed}"] if args.seed is not None else [])]
    world = load_world(args.scenario, _kinematics(), overrides)
    script = ApproachScript(approach_s=args.approach_s, hold_s=args.hold_s)
    run = _with_progress(
        f"tracking {world.scenario.name}",
        lambda progress: run_tracking(world, _kinematics(), script, progress=progress),
        quiet=args.json,
    )
    if args.json:
        print(json.dumps(run.summary, indent=2))
    else:
        for key, value in run.summary.items():
            print(f"{key:28s} {value}")
    return 0


def _controller_config(args: argparse.Namespace):
    from server.engine.controller import ControllerConfig, InteractionChoice

    return ControllerConfig(
        interaction=InteractionChoice(args.interaction),
        fixed_gain=args.fixed_gain,
        secondary_task=not args.no_secondary_task,
        convergence_threshold=args.threshold,
        convergence_depth_tolerance_m=(
            args.depth_tolerance_mm / 1e3 if args.depth_tolerance_mm > 0 else None
        ),
    )


def _cmd_run(args: argparse.Namespace) -> int:
    """One servo job in simulation, scored against ground truth."""
    from server.scenario import load_world
    from server.servo_run import RunOptions, run_servo, save_record

    overrides = [*args.set, *([f"seed={args.seed}"] if args.seed is not None else [])]
    world = load_world(args.scenario, _kinematics(), overrides)
    options = RunOptions(
        controller=_controller_config(args),
        hold_s=args.hold_s,
        from_model=args.from_model,
        command_space=args.command_space,
        duration_s=args.duration,
    )

    def work(progress):
        report = None if progress is None else lambda t, total: progress(round(t, 2), total)
        return run_servo(world, _kinematics(), options, progress=report)

    run = _with_progress(f"servoing {world.scenario.name}", work, quiet=args.json)
    if args.record is not None:
        from server.report import draw_report

        save_record(run, args.record)
        draw_report(args.record)
    if args.json:
        print(json.dumps(run.summary, indent=2))
    else:
        for key, value in run.summary.items():
            print(f"{key:28s} {value}")
        if args.record is not None:
            print(f"record and figure in {args.record}")
    return 0 if run.summary["converged"] else 1


def _cmd_report(args: argparse.Namespace) -> int:
    """Draw the paper's figure for a recorded run."""
    from server.report import draw_report

    try:
        out = draw_report(args.run_dir, args.out)
    except (FileNotFoundError, ValueError, KeyError) as error:
        print(f"orchard-servo report: {error}", file=sys.stderr)
        return 2
    print(out)
    return 0


def _cmd_serve(args: argparse.Namespace) -> int:
    """The FastAPI server with the engine on the simulated (or real) arm and camera."""
    import uvicorn

    from server.api.app import ServerSettings, check_bind, create_app
    from server.runtime.host import HostSettings
    from server.scenario import resolve_path

    resolve_path(args.scenario)
    settings = ServerSettings(
        host=args.host,
        port=args.port,
        data_dir=args.data_dir,
        auth=not args.no_auth,
        engine=HostSettings(
            scenario=args.scenario,
            robot=args.robot,
            camera=args.camera,
            deadman_s=args.deadman_s,
            view3d=not args.no_view,
        ),
    )
    try:
        check_bind(settings)
    except ValueError as error:
        print(f"orchard-servo serve: {error}", file=sys.stderr)
        return 2

    def announce(app) -> None:
        for role, token in app.state.new_tokens:
            print(f"first start: {role} token (shown once): {token}", file=sys.stderr)
        where = f"http://{args.host}:{args.port}"
        print(f"orchard-servo: dashboard {where}/  API docs {where}/docs", file=sys.stderr)

    app = create_app(settings, on_ready=announce)
    uvicorn.run(app, host=args.host, port=args.port, log_level="warning")
    return 0


def _cmd_token(args: argparse.Namespace) -> int:
    """Create, revoke or list API tokens in the data directory's store."""
    from server.store import Store

    store = Store(args.data_dir)
    try:
        if args.token_command == "create":
            token, info = store.create_token(args.role, args.label)
            store.audit("cli", "admin", "token create", f"{info.token_id} {info.role}")
            print(f"{info.token_id} {info.role}: {token}")
        elif args.token_command == "revoke":
            if not store.revoke_token(args.token_id):
                print(f"orchard-servo token: no live token {args.token_id}", file=sys.stderr)
                return 1
            store.audit("cli", "admin", "token revoke", args.token_id)
            print(f"revoked {args.token_id}")
        else:
            for info in store.tokens():
                state = "revoked" if info.revoked else "live"
                print(f"{info.token_id}  {info.role:9s} {state:8s} {info.label}")
    finally:
        store.close()
    return 0


def _with_progress(description: str, work, quiet: bool):
    """Run ``work(progress)`` with a rich progress bar on stderr (none when quiet)."""
    if quiet:
        return work(None)
    from rich.console import Console
    from rich.progress import Progress

    with Progress(console=Console(stderr=True), transient=True) as bar:
        task = bar.add_task(description, total=None)

        def advance(done: int, total: int) -> None:
            bar.update(task, completed=done, total=total)

        return work(advance)


def _add_scenario_args(parser: argparse.ArgumentParser, default: str | None = None) -> None:
    parser.add_argument("--scenario", default=default, required=default is None, help=SCENARIO_HELP)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=SET_HELP)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every subcommand registered."""
    parser = argparse.ArgumentParser(
        prog="orchard-servo",
        description="Visual servoing of an eye-in-hand camera onto apples (Häni & Isler 2016).",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    urdf = sub.add_parser("urdf", help="generate (if needed) and show the Mico URDF")
    urdf.add_argument("--print-path", action="store_true", help="print only the URDF's path")
    urdf.add_argument("--regenerate", action="store_true", help="regenerate even if cached")
    urdf.set_defaults(handler=_cmd_urdf)

    scenarios = sub.add_parser("scenarios", help="list the built-in scenarios")
    scenarios.set_defaults(handler=_cmd_scenarios)

    snapshot = sub.add_parser("sim-snapshot", help="write the simulated camera's first frame")
    _add_scenario_args(snapshot)
    snapshot.add_argument("--out", type=Path, required=True, help="PNG file to write")
    snapshot.add_argument("--truth", action="store_true", help="draw the true ellipses")
    snapshot.add_argument("--time", type=float, default=0.0, help="scene time (s), default 0")
    snapshot.set_defaults(handler=_cmd_sim_snapshot)

    sim = sub.add_parser("sim", help="run the simulated arm and orchard headless in real time")
    _add_scenario_args(sim, default="outdoor-wind")
    sim.add_argument("--out", type=Path, default=Path("out/live"), help="folder for frames")
    sim.add_argument("--duration", type=float, default=0.0, help="seconds to run (0: forever)")
    sim.add_argument("--keep-every", type=int, default=30, help="keep one frame in N on disk")
    sim.set_defaults(handler=_cmd_sim)

    detect = sub.add_parser("detect", help="apple candidates in photographs (adaptive Hough)")
    detect.add_argument("images", nargs="+", type=Path, metavar="IMAGE", help="image files")
    detect.add_argument("--json", action="store_true", help='print {"file": [[cx, cy, r, score]]}')
    detect.set_defaults(handler=_cmd_detect)

    track = sub.add_parser("track", help="run the tracker along a scripted approach")
    _add_scenario_args(track)
    track.add_argument("--seed", type=int, help="override the scenario's master seed")
    track.add_argument("--approach-s", type=float, default=4.0, help="approach duration (s)")
    track.add_argument("--hold-s", type=float, default=1.0, help="hold at the end (s)")
    track.add_argument("--json", action="store_true", help="print the summary as JSON")
    track.set_defaults(handler=_cmd_track)

    run = sub.add_parser("run", help="one servo job in simulation (JSON summary, record)")
    _add_scenario_args(run)
    run.add_argument("--seed", type=int, help="override the scenario's master seed")
    run.add_argument("--json", action="store_true", help="print the summary as JSON")
    run.add_argument("--record", type=Path, help="folder for the time series, frames and figure")
    run.add_argument(
        "--interaction",
        choices=("current", "desired", "mean"),
        default="current",
        help="interaction matrix the law inverts (default current)",
    )
    run.add_argument(
        "--fixed-gain", type=float, help="the paper's constant-gain law instead of adaptive"
    )
    run.add_argument(
        "--no-secondary-task", action="store_true", help="no null-space task toward the normal"
    )
    run.add_argument(
        "--threshold", type=float, default=1e-4, help="convergence: sum of squared errors"
    )
    run.add_argument(
        "--depth-tolerance-mm",
        type=float,
        default=10.0,
        help="convergence also needs the estimated depth this close to the inspection distance"
        " (mm; 0: the paper's criterion alone)",
    )
    run.add_argument(
        "--from-model",
        action="store_true",
        help="first move to the initial view pose from the apple's sphere model",
    )
    run.add_argument(
        "--command-space",
        choices=("cartesian", "joint"),
        default="cartesian",
        help="send Cartesian tool twists or joint rates (damped least squares)",
    )
    run.add_argument("--hold-s", type=float, default=2.0, help="hold after convergence (s)")
    run.add_argument("--duration", type=float, help="give up after this long (simulated s)")
    run.set_defaults(handler=_cmd_run)

    report = sub.add_parser("report", help="draw the paper's figure for a recorded run")
    report.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="a folder from run --record")
    report.add_argument("--out", type=Path, help="PNG to write (default RUN_DIR/figure.png)")
    report.set_defaults(handler=_cmd_report)

    serve = sub.add_parser("serve", help="the dashboard and REST API on the simulated arm")
    serve.add_argument("--host", default="127.0.0.1", help="bind address (default loopback)")
    serve.add_argument("--port", type=int, default=8000)
    serve.add_argument("--robot", choices=("sim",), default="sim", help="arm driver")
    serve.add_argument("--camera", choices=("sim",), default="sim", help="camera driver")
    serve.add_argument("--scenario", default="outdoor-wind", help=SCENARIO_HELP)
    serve.add_argument("--data-dir", type=Path, default=Path("data"), help="database and runs")
    serve.add_argument(
        "--deadman-s", type=float, default=0.5, help="lease heartbeat timeout that stops the arm"
    )
    serve.add_argument("--no-auth", action="store_true", help="no tokens (loopback only)")
    serve.add_argument("--no-view", action="store_true", help="no 3-D arm view (viser)")
    serve.set_defaults(handler=_cmd_serve)

    token = sub.add_parser("token", help="create, revoke or list API tokens")
    token_sub = token.add_subparsers(dest="token_command", required=True, metavar="ACTION")
    create = token_sub.add_parser("create", help="print a new token for a role")
    create.add_argument(
        "--role", choices=("observer", "operator", "planner", "admin"), required=True
    )
    create.add_argument("--label", default="", help="who or what the token is for")
    revoke = token_sub.add_parser("revoke", help="revoke a token by id")
    revoke.add_argument("token_id", metavar="TOKEN_ID")
    token_sub.add_parser("list", help="list the tokens (ids and roles)")
    for parser_ in (create, revoke, token_sub.choices["list"]):
        parser_.add_argument("--data-dir", type=Path, default=Path("data"))
    token.set_defaults(handler=_cmd_token)

    bench = sub.add_parser("bench", help="run a benchmark")
    bench_sub = bench.add_subparsers(dest="benchmark", required=True, metavar="BENCHMARK")
    render = bench_sub.add_parser("render", help="simulated camera rendering speed (one core)")
    _add_scenario_args(render, default="outdoor-wind")
    render.add_argument("--frames", type=int, default=300, help="frames to time")
    render.add_argument("--json", action="store_true", help="print the result as JSON")
    render.add_argument("--out", type=Path, help="also write the JSON result to this file")
    render.set_defaults(handler=_cmd_bench)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the console script."""
    from server.scenario import ScenarioError

    parser = build_parser()
    args = parser.parse_args(argv)
    handler: Callable[[argparse.Namespace], int] = args.handler
    try:
        return handler(args)
    except ScenarioError as error:
        print(f"orchard-servo: scenario error:\n{error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
