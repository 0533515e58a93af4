"""``endoservo``: the command line.

Exit codes: 0 ok, 1 an internal error (a defect: one line, the traceback with
``--verbose``), 2 bad input (config, arguments, files, a drive that cannot be brought up),
3 fault during a run, 130 interrupted.

Every subcommand takes ``-v/--verbose`` (debug messages with time and source, tracebacks)
and ``-q/--quiet`` (warnings and errors only, no progress bars). Messages go through
``logging`` to stderr, each error one line starting ``endoservo:``; results go to stdout.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from drivers.camera import CameraError
from drivers.can.errors import CanError
from drivers.teleop.scripted import ScriptError
from estimator.calibration.errors import CalibrationError

from .config import ConfigError, format_config, load_config
from .errors import EXIT_BAD_INPUT, EXIT_INTERNAL, EXIT_INTERRUPTED, EXIT_OK, InputError

log = logging.getLogger("endoservo")


class _Format(logging.Formatter):
    """Errors as ``endoservo: message``, warnings flagged, info as is; with --verbose, time
    and source on every line."""

    def __init__(self, verbose: bool) -> None:
        super().__init__()
        self.verbose = verbose

    def format(self, record: logging.LogRecord) -> str:
        msg = record.getMessage()
        if self.verbose:
            text = f"{self.formatTime(record, '%H:%M:%S')} {record.levelname.lower():<7} " \
                   f"{record.name}: {msg}"
            if record.exc_info:
                text += "\n" + self.formatException(record.exc_info)
            return text
        if record.levelno >= logging.ERROR:
            return msg if getattr(record, "plain", False) else f"endoservo: {msg}"
        if record.levelno >= logging.WARNING:
            return f"endoservo: warning: {msg}"
        return msg


def setup_logging(verbose: bool = False, quiet: bool = False) -> None:
    root = logging.getLogger()
    for h in list(root.handlers):
        if getattr(h, "_endoservo", False):
            root.removeHandler(h)
    handler = logging.StreamHandler(sys.stderr)
    handler._endoservo = True
    handler.setFormatter(_Format(verbose))
    root.addHandler(handler)
    root.setLevel(logging.DEBUG if verbose else logging.WARNING if quiet else logging.INFO)
    # the CAN libraries narrate every NMT command and SDO transfer at INFO: theirs only
    # with --verbose; their warnings and errors always
    for name in ("canopen", "can"):
        logging.getLogger(name).setLevel(logging.DEBUG if verbose else logging.WARNING)


OUT_FOLDER_COMMANDS = ("sim", "run", "render")  # their --out is a folder (estimate: a CSV)


def _out_folder_problem(path: Path) -> str | None:
    """Why ``path`` cannot be an output folder (it is made here when missing), or None;
    checked before a run, so a run's results are never lost to it at the end."""
    if path.exists() and not path.is_dir():
        return f"--out {path}: exists and is not a folder"
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        return f"--out {path}: cannot make the folder: {exc.strerror or exc}"
    return None


def _fail(message: str) -> int:
    log.error("%s", message)
    return EXIT_BAD_INPUT


MAX_DURATION_S = 3600.0  # a run's per-cycle log is kept in memory: about 0.3 GB an hour


def _duration_problem(seconds: float) -> str | None:
    """Why ``--duration-s`` cannot be run, or None."""
    if not 0.0 < seconds <= MAX_DURATION_S:  # NaN fails too
        return (f"--duration-s {seconds:g}: expected more than 0 and at most "
                f"{MAX_DURATION_S:g} s (each cycle is logged in memory)")
    return None


def _whole_number(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None


def _seed(text: str) -> int:
    """A seed: a whole number >= 0 (numpy's generators take no other)."""
    value = _whole_number(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"{value} is negative; a seed is >= 0")
    return value


def _port(text: str) -> int:
    """A TCP/UDP port on 127.0.0.1: 0 (any free one) to 65535."""
    value = _whole_number(text)
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"{value} is outside 0-65535")
    return value


SCRIPT_HELP = ("teleop script: eight (default: figure-eight and steps), circle, steps, or a CSV "
               "file (time_s, instrument, x_mm/y_mm/z_mm or dx_mm/dy_mm/dz_mm)")


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="endoservo",
        description="Visual servoing of flexible endoscopic instruments.")
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("-v", "--verbose", action="store_true",
                        help="debug messages with time and source, tracebacks")
    common.add_argument("-q", "--quiet", action="store_true",
                        help="warnings and errors only, no progress bars")
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser = _with_parents(sub.add_parser, common)
    check = sub.add_parser("check-config", help="validate a config and print it resolved")
    check.add_argument("file", help="TOML config file")
    bench = sub.add_parser("bench", help="benchmarks that print their figures")
    bench.add_argument("what", choices=["estimator", "can", "images", "servo", "calibration"])
    bench.add_argument("--config", default=None,
                       help="TOML config (default: the embedded configs/sim.toml)")
    bench.add_argument("--json", action="store_true", help="print one JSON object")
    bench.add_argument("--frames", type=int, default=None,
                       help="estimator: frames per instrument (default 2000, at least 100); "
                            "images: frames per sequence (default 300, at least 300)")
    bench.add_argument("--seed", type=_seed, default=0)
    sim = sub.add_parser("sim", help="the closed loop in simulation (the main job)")
    sim.add_argument("--config", default=None)
    sim.add_argument("--duration-s", type=float, default=None,
                     help="simulated seconds (default: the teleop script, about 21 s)")
    sim.add_argument("--out", default="out/sim", help="folder for report.json and telemetry")
    sim.add_argument("--realtime", action="store_true", help="pace the loop by the wall clock")
    sim.add_argument("--law", choices=["ibvs", "tip"], default="ibvs")
    sim.add_argument("--camera", choices=["render", "points"], default="render")
    sim.add_argument("--no-baseline", action="store_true",
                     help="skip the open-loop run (camera feedback off)")
    sim.add_argument("--seed", type=_seed, default=0)
    sim.add_argument("--script", default="eight", help=SCRIPT_HELP)
    sim.add_argument("--teleop", choices=["script", "udp"], default="script",
                     help="udp: JSON datagrams on 127.0.0.1 (needs --realtime)")
    sim.add_argument("--udp-port", type=_port, default=0, help="0: any free port")
    sim.add_argument("--no-record", action="store_true",
                     help="skip telemetry.mcap, can.log and annotated.mp4 (the report, CSVs "
                          "and plots are still written): a faster run")
    sim.add_argument("--bus", choices=["direct", "virtual"], default="direct",
                     help="the simulated drives' CAN bus: direct (synchronous, default) or "
                          "python-can's threaded virtual bus; same frames, same results")
    run = sub.add_parser("run", help="the controller in real time on the configured bus")
    run.add_argument("--config", default=None, help="e.g. configs/hil.toml")
    run.add_argument("--duration-s", type=float, default=30.0)
    run.add_argument("--out", default="out/run")
    run.add_argument("--teleop", choices=["script", "udp"], default="script")
    run.add_argument("--udp-port", type=_port, default=0, help="0: any free port")
    run.add_argument("--script", default="eight", help=SCRIPT_HELP + " (with --teleop script)")
    run.add_argument("--camera", default="off",
                     help="camera feedback: off (default, encoders only), stream://HOST:PORT "
                          "(e.g. drives-sim --camera-port), device:N, or a video/image folder")
    run.add_argument("--camera-latency-ms", type=float, default=0.0,
                     help="device or file cameras: how long before its read a frame was taken")
    render = sub.add_parser("render", help="render a simulated endoscope sequence, board "
                                           "views or exit-calibration images")
    render.add_argument("what", nargs="?", choices=["sequence", "board", "exit"],
                        default="sequence",
                        help="sequence (default): frames at teleoperation speeds; board: "
                             "calibration board views; exit: the instruments at the "
                             "exit-calibration poses, approached from below")
    render.add_argument("--config", default=None)
    render.add_argument("--out", required=True, help="output folder")
    render.add_argument("--frames", type=int, default=None,
                        help="frames (default 300; board views: 20)")
    render.add_argument("--seed", type=_seed, default=0)
    render.add_argument("--no-markers", action="store_true", help="instruments without bands")
    render.add_argument("--blurred", type=int, default=0,
                        help="board: render the last N views out of focus")
    _board_arguments(render, required=False)
    rp = sub.add_parser("replay", help="re-run the estimator on a recording's frames and "
                                       "compare with the recorded estimates")
    rp.add_argument("file", help="telemetry.mcap of a run")
    rp.add_argument("--config", default=None,
                    help="config to estimate with (default: the one stored in the file)")
    rp.add_argument("--json", action="store_true")
    rep = sub.add_parser("report", help="plots and report.html of a run folder, from its files")
    rep.add_argument("folder", help="a folder written by 'endoservo sim'")
    calibrate = sub.add_parser("calibrate", help="calibrate the camera, the channel exits or "
                                                 "the marker colours")
    csub = calibrate.add_subparsers(dest="what", required=True)
    csub.add_parser = _with_parents(csub.add_parser, common)
    cam = csub.add_parser("camera", help="intrinsics from board images")
    cam.add_argument("--images", required=True, help="folder of board images (PNG/JPEG)")
    _board_arguments(cam, required=True)
    cam.add_argument("--model", choices=["pinhole", "fisheye"], required=True)
    cam.add_argument("--out", required=True, help="TOML file for the [camera] section")
    ext = csub.add_parser("exit", help="channel-exit poses from images at known joints")
    ext.add_argument("--config", default=None)
    ext.add_argument("--images", required=True)
    ext.add_argument("--joints", required=True,
                     help="CSV: frame,time_s,instrument,q1_mm,q2_rad,q3_rad (frame = index of "
                          "the image in sorted order)")
    ext.add_argument("--out", required=True, help="TOML file for the [[instruments]] blocks")
    ext.add_argument("--bending-length", choices=("auto", "fit", "fixed"), default="auto",
                     help="fit the bending length (fit), keep the config's (fixed), or fit it "
                          "only when the images reject the config's (auto, the default)")
    ext.add_argument("--fit-marker-offsets", action="store_true",
                     help="also fit b_offset_mm and tip_offset_mm")
    mk = csub.add_parser("markers", help="marker colour ranges from sample images")
    mk.add_argument("--config", default=None)
    mk.add_argument("--images", required=True)
    mk.add_argument("--joints", default=None,
                    help="joint readings of the images (default: joints.csv or encoders.csv "
                         "beside them)")
    mk.add_argument("--out", required=True, help="TOML file for the [markers] section")
    mk.add_argument("--preview", default=None,
                    help="folder for one preview image per marker (default: beside --out)")
    est = sub.add_parser("estimate", help="estimate the instruments from images or a video")
    est.add_argument("--config", default=None)
    est.add_argument("--input", required=True, help="image folder (sorted PNG/JPEG) or video")
    est.add_argument("--method", default="marker", help="marker | markerless")
    est.add_argument("--out", required=True, help="CSV, one row per frame and instrument")
    est.add_argument("--encoders", default=None,
                     help="encoder log CSV (default: encoders.csv beside the images)")
    est.add_argument("--video", default=None, help="annotated mp4 of the estimates")
    drives = sub.add_parser("drives-sim", help="run the simulated drives and plant on the "
                                               "configured bus (hardware-in-the-loop)")
    drives.add_argument("--config", default=None, help="TOML config (e.g. configs/hil.toml)")
    drives.add_argument("--start-server", action="store_true",
                        help="also start the python-can-remote server (remote bus only)")
    drives.add_argument("--log", default=None, help="candump .log of all traffic")
    drives.add_argument("--camera-port", type=_port, default=None,
                        help="also render the simulated endoscope at 30 fps and stream it on "
                             "127.0.0.1:PORT (0: any free port, printed)")
    drives.add_argument("--truth", default=None,
                        help="with --camera-port: CSV of each frame's true tips")
    return parser


def _with_parents(add_parser, common):
    """``add_parser`` giving every subcommand the common options."""
    def add(name, **kwargs):
        return add_parser(name, parents=[common], **kwargs)
    return add


def _board_arguments(parser, required: bool) -> None:
    parser.add_argument("--board", choices=["chessboard", "charuco"], required=required,
                        default=None if required else "chessboard")
    parser.add_argument("--rows", type=int, required=required, default=None if required else 7,
                        help="squares down the board")
    parser.add_argument("--cols", type=int, required=required, default=None if required else 9,
                        help="squares across the board")
    parser.add_argument("--square-mm", type=float, required=required,
                        default=None if required else 2.0)
    parser.add_argument("--marker-mm", type=float, default=None,
                        help="charuco: the markers' side (default 0.7 of the square)")
    parser.add_argument("--dictionary", default="4x4_50", help="charuco: the ArUco dictionary")


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    setup_logging(args.verbose, args.quiet)
    try:
        return _main(args)
    except KeyboardInterrupt:
        log.error("interrupted")
        return EXIT_INTERRUPTED
    except Exception as exc:  # a defect: one line, the traceback with --verbose
        log.error("internal error: %s: %s%s", type(exc).__name__, exc,
                  "" if args.verbose else " (run with --verbose for the traceback)",
                  exc_info=args.verbose)
        return EXIT_INTERNAL


def _main(args) -> int:
    try:
        if args.command == "check-config":
            print(format_config(load_config(args.file)), end="")
            return EXIT_OK
        if args.command == "replay":
            import json

            from .images import progress_bar
            from .replay import print_result, replay

            result = replay(Path(args.file), load_config(args.config) if args.config
                            else None, None if args.json else progress_bar("replay"))
            if args.json:
                print(json.dumps(result, indent=2))
            else:
                print_result(result)
            return EXIT_OK
        if args.command == "report":
            from .report import write_report

            print(f"report: {write_report(Path(args.folder))}")
            return EXIT_OK
        if args.command in OUT_FOLDER_COMMANDS and getattr(args, "out", None):
            problem = _out_folder_problem(Path(args.out))
            if problem is not None:
                return _fail(problem)
        if args.command == "calibrate" or args.command == "render" and args.what != "sequence":
            return _calibrate(args)
        if args.command == "bench" and args.frames is not None and \
                args.what not in ("estimator", "images"):
            return _fail(f"--frames applies to bench estimator and bench images, not to "
                         f"bench {args.what}")
        config = load_config(args.config)
        if args.command in ("render", "estimate"):
            return _images(args, config)
        if args.command == "sim":
            from servo.law import LawKind

            from . import sim
            from .images import progress_bar

            if args.duration_s is not None and (problem := _duration_problem(args.duration_s)):
                return _fail(problem)
            opts = sim.SimOptions(duration_s=args.duration_s, realtime=args.realtime,
                                  law=LawKind(args.law), camera=args.camera,
                                  baseline=not args.no_baseline, seed=args.seed,
                                  script=args.script, teleop=args.teleop,
                                  udp_port=args.udp_port, bus=args.bus,
                                  record=not args.no_record)
            return sim.main(config, opts, Path(args.out), progress_bar("sim"))
        if args.command == "bench" and args.what == "servo":
            from . import bench_servo

            return bench_servo.main(config, args.json)
        if args.command == "bench" and args.what == "calibration":
            from . import bench_calibration

            return bench_calibration.main(config, args.json, args.seed)
        if args.command == "bench" and args.what == "images":
            from . import bench_images

            frames = bench_images.FRAMES if args.frames is None else args.frames
            if frames < bench_images.FRAMES:
                return _fail(f"--frames must be >= {bench_images.FRAMES}: the benchmark's "
                             "sequences are at least that long")
            return bench_images.main(config, args.json, args.seed, frames)
        if args.command == "run":
            from . import run

            if problem := _duration_problem(args.duration_s):
                return _fail(problem)
            return run.main(config, args.duration_s, Path(args.out), args.teleop,
                            args.udp_port, args.script, args.camera,
                            args.camera_latency_ms / 1e3)
        if args.command == "drives-sim":
            from . import drives_sim

            return drives_sim.main(config, args.start_server, args.log, args.camera_port,
                                   args.truth)
        if args.command == "bench" and args.what == "can":
            from . import bench_can

            return bench_can.main(config, args.json)
        if args.command == "bench":
            from . import bench_estimator

            frames = bench_estimator.FRAMES if args.frames is None else args.frames
            if frames < 100:
                return _fail("--frames must be >= 100")
            return bench_estimator.main(config, args.json, frames, args.seed)
    except ConfigError as exc:
        for line in exc.errors:
            log.error("%s", line, extra={"plain": True})  # each line names its file
        return EXIT_BAD_INPUT
    except CanError as exc:  # DriveSetupError included: nothing was enabled
        return _fail(str(exc))
    except ScriptError as exc:
        return _fail(str(exc))
    except (CameraError, CalibrationError, InputError) as exc:
        return _fail(str(exc))
    return EXIT_OK


def _calibrate(args) -> int:
    from estimator.calibration.board import Board

    from . import calibrate, images

    board = None
    if getattr(args, "board", None):
        board = Board(args.board, args.rows, args.cols, args.square_mm, args.marker_mm,
                      args.dictionary)
    if args.command == "calibrate" and args.what == "camera":
        return calibrate.camera_command(Path(args.images), board, args.model,
                                        Path(args.out))
    config = load_config(args.config)
    if args.command == "render":
        out = Path(args.out)
        if args.what == "board":
            count = 20 if args.frames is None else args.frames
            if count < 1 or not 0 <= args.blurred <= count:
                raise images.InputError("--frames must be >= 1 and --blurred in "
                                        "[0, frames]")
            calibrate.render_board_dir(config, out, board, count, args.seed, args.blurred)
            print(f"rendered {count} board views to {out / 'frames'}; poses in "
                  f"{out / 'truth.csv'}, the camera in {out / 'camera_truth.toml'}")
        else:
            readings, _ = calibrate.render_exit_dir(config, out, args.seed)
            print(f"rendered {len(readings)} exit-calibration images to {out / 'frames'}; "
                  f"motor readings in {out / 'joints.csv'}, true joints in "
                  f"{out / 'truth.csv'}")
        return EXIT_OK
    if args.what == "exit":
        from estimator.calibration.exit import ExitOptions

        options = ExitOptions(fit_bending_length={"auto": "auto", "fit": True,
                                                  "fixed": False}[args.bending_length],
                              fit_marker_offsets=args.fit_marker_offsets)
        return calibrate.exit_command(config, Path(args.images), Path(args.joints),
                                      Path(args.out), options)
    return calibrate.markers_command(config, Path(args.images),
                                     Path(args.joints) if args.joints else None,
                                     Path(args.out),
                                     Path(args.preview) if args.preview else None)


def _images(args, config) -> int:
    from . import images

    if args.command == "render":
        frames = 300 if args.frames is None else args.frames
        if frames < 1:
            raise images.InputError("--frames must be >= 1")
        out = Path(args.out)
        images.render_dir(config, out, frames, args.seed, not args.no_markers,
                          images.progress_bar("render"))
        print(f"rendered {frames} frames to {out / 'frames'}; truth in "
              f"{out / 'truth.csv'}, encoder readings in {out / 'encoders.csv'}")
        return EXIT_OK
    failed = images.estimate(config, Path(args.input), args.method, Path(args.out),
                             Path(args.encoders) if args.encoders else None,
                             Path(args.video) if args.video else None,
                             images.progress_bar("estimate"),
                             log=lambda *a, **k: print(*a, **k))
    print(f"estimates in {args.out}" + (f"; {failed} frames could not be read" if failed
                                         else ""))
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
