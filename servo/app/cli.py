"""``endoservo``: the command line.

Exit codes: 0 ok, 1 an internal error (a defect: one line, the traceback with
``--verbose``), 2 bad input (config, arguments, files, a drive that cannot be brought up),
3 fault during a run, 130 interrupted.

Every subcommand takes ``-v/--verbose`` (debug messages with time and source, tracebacks)
and ``-q/--quiet`` (warnings and errors only, no progress bars). Messages go through
``logging`` to stderr, each error one line starting ``endoservo:``; results go to stdout.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path

from drivers.camera import CameraError
from drivers.can.errors import CanError
from drivers.teleop.base import TeleopError
from estimator.calibration.errors import CalibrationError
from servo.app.parser import parser
from servo.app.progress import message_line, progress_bar
from servo.config import ConfigError, default_config_path, format_config, load_config
from servo.errors import EXIT_BAD_INPUT, EXIT_INTERNAL, EXIT_INTERRUPTED, EXIT_OK, InputError
from servo.loop import MAX_DURATION_S

log = logging.getLogger("endoservo")

# every package's bad input, one line and exit code 2: the servo's own tree (`servo.errors`),
# the CAN layer's (a drive that cannot be brought up: nothing was enabled), a teleop source,
# a camera source, a calibration
BAD_INPUT = (InputError, CanError, TeleopError, CameraError, CalibrationError)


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
            return f"endoservo: {msg}"
        if record.levelno >= logging.WARNING:
            return f"endoservo: warning: {msg}"
        return msg


class _Handler(logging.StreamHandler):
    """The program's own handler on the root logger (set up again, it replaces itself); a
    message never lands on a progress bar's line."""

    def emit(self, record: logging.LogRecord) -> None:
        with message_line():
            super().emit(record)


def setup_logging(verbose: bool = False, quiet: bool = False) -> None:
    root = logging.getLogger()
    for h in list(root.handlers):
        if isinstance(h, _Handler):
            root.removeHandler(h)
    handler = _Handler(sys.stderr)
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




def _duration_problem(seconds: float) -> str | None:
    """Why ``--duration-s`` cannot be run, or None."""
    if not 0.0 < seconds <= MAX_DURATION_S:  # NaN fails too
        return (f"--duration-s {seconds:g}: expected more than 0 and at most "
                f"{MAX_DURATION_S:g} s (each cycle is logged in memory)")
    return None


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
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
        if args.command in _WITHOUT_CONFIG:
            return _WITHOUT_CONFIG[args.command](args)
        if args.command in OUT_FOLDER_COMMANDS and getattr(args, "out", None):
            problem = _out_folder_problem(Path(args.out))
            if problem is not None:
                return _fail(problem)
        if args.command == "calibrate" or args.command == "render" and args.what != "sequence":
            return _calibrate(args)
        if args.command == "bench" and args.looks is not None and args.what != "images":
            return _fail(f"--looks applies to bench images, not to bench {args.what}")
        if args.command == "bench" and args.no_encoders and args.what != "images":
            return _fail(f"--no-encoders applies to bench images, not to bench {args.what}")
        if args.command == "bench" and args.frames is not None and \
                args.what not in ("estimator", "images"):
            return _fail(f"--frames applies to bench estimator and bench images, not to "
                         f"bench {args.what}")
        if args.command == "bench" and args.what == "hil" and args.config is None:
            # its targets are the shipped HIL config's (its transport, its priority)
            hil = default_config_path().with_name("hil.toml")
            args.config = str(hil) if hil.is_file() else None
        config = load_config(args.config, drives=_drives_up(args))
        return _WITH_CONFIG[args.command](args, config)
    except ConfigError as exc:
        for line in exc.errors:
            log.error("%s", line)  # each line names its file, after the program's name
        return EXIT_BAD_INPUT
    except BAD_INPUT as exc:
        return _fail(str(exc))


def _drives_up(args) -> bool:
    """Whether the command brings the drives up (and so needs the EDS and the CAN log)."""
    return args.command in ("sim", "run", "drives-sim") or (
        args.command == "bench" and args.what in ("servo", "can", "faults", "hil"))


def _check_config(args) -> int:
    print(format_config(load_config(args.file, drives=True)), end="")
    return EXIT_OK


def _ros2_config(args, config) -> int:
    from servo.ros2.peer import cyclone_config

    print(cyclone_config(config.ros2.allow_network))
    return EXIT_OK


def _replay(args) -> int:
    import json

    from .replay import print_result, replay

    result = replay(Path(args.file), load_config(args.config) if args.config
                    else None, None if args.json else progress_bar("replay"))
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print_result(result)
    return EXIT_OK


def _report(args) -> int:
    from servo.report.page import write_report

    print(f"report: {write_report(Path(args.folder))}")
    return EXIT_OK


def _sim(args, config) -> int:
    from servo.app import sim
    from servo.law import LawKind


    if args.duration_s is not None and (problem := _duration_problem(args.duration_s)):
        return _fail(problem)
    from servo.record.candump import can_log_problem
    from servo.record.live import live_port_problem

    if (problem := can_log_problem(args.can_log)) is not None:
        return _fail(f"--can-log {args.can_log}: {problem}")
    if args.live is not None and (problem := live_port_problem(args.live)) is not None:
        return _fail(problem)
    opts = sim.SimOptions(duration_s=args.duration_s, realtime=args.realtime,
                          law=None if args.law is None else LawKind(args.law), camera=args.camera,
                          baseline=not args.no_baseline, seed=args.seed,
                          script=args.script, teleop=args.teleop,
                          udp_port=args.udp_port, bus=args.bus,
                          record=not args.no_record, can_log=args.can_log,
                          ros2=args.ros2 or args.teleop == "ros2", live=args.live)
    return sim.main(config, opts, Path(args.out), progress_bar("sim"))


def _run(args, config) -> int:
    from servo.app import run

    if problem := _duration_problem(args.duration_s):
        return _fail(problem)
    from servo.record.live import live_port_problem

    if args.live is not None and (problem := live_port_problem(args.live)) is not None:
        return _fail(problem)
    if not 0.0 <= args.camera_latency_ms <= 10_000.0:  # NaN fails too
        return _fail(f"--camera-latency-ms {args.camera_latency_ms:g}: expected 0 to 10000 ms "
                     "(how long after its capture a frame arrives)")
    return run.main(config, args.duration_s, Path(args.out), args.teleop, args.udp_port,
                    args.script, args.camera, args.camera_latency_ms / 1e3, args.ros2,
                    args.live)


def _drives_sim(args, config) -> int:
    from servo.app import drives_sim

    return drives_sim.main(config, args.start_server, args.log, args.camera_port, args.truth)


def _bench(args, config) -> int:
    if args.what == "servo":
        from servo.bench import servo as bench_servo

        return bench_servo.main(config, args.json)
    if args.what == "calibration":
        from servo.bench import calibration as bench_calibration

        return bench_calibration.main(config, args.json, args.seed)
    if args.what == "can":
        from servo.bench import can as bench_can

        return bench_can.main(config, args.json)
    if args.what == "faults":
        from servo.bench import faults as bench_faults

        return bench_faults.main(config, args.json)
    if args.what == "hil":
        from servo.bench import hil as bench_hil

        return bench_hil.main(config, args.json)
    if args.what == "teleop":
        from servo.bench import teleop as bench_teleop

        return bench_teleop.main(config, args.json)
    if args.what == "images":
        from servo.bench import images as bench_images

        frames = bench_images.FRAMES if args.frames is None else args.frames
        if frames < bench_images.FRAMES:
            return _fail(f"--frames must be >= {bench_images.FRAMES}: the benchmark's "
                         "sequences are at least that long")
        looks = bench_images.LOOKS if args.looks is None else args.looks
        if looks < 0:
            return _fail("--looks must be >= 0")
        return bench_images.main(config, args.json, args.seed, frames, looks,
                                 encoders=not args.no_encoders)
    from servo.bench import estimator as bench_estimator

    frames = bench_estimator.FRAMES if args.frames is None else args.frames
    if frames < 100:
        return _fail("--frames must be >= 100")
    return bench_estimator.main(config, args.json, frames, args.seed)


def _calibrate(args) -> int:
    from estimator.calibration.board import Board
    from servo.app import calibrate, images

    board = None
    if getattr(args, "board", None):
        board = Board(args.board, args.rows, args.cols, args.square_mm, args.marker_mm,
                      args.dictionary)
    if args.command == "calibrate" and args.what == "camera":
        if board is None:
            raise images.InputError("calibrate camera needs --board")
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
            if board is None:
                raise images.InputError("render board needs --board")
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

        fit: dict[str, bool | str] = {"auto": "auto", "fit": True, "fixed": False}
        options = ExitOptions(fit_bending_length=fit[args.bending_length],
                              fit_marker_offsets=args.fit_marker_offsets)
        return calibrate.exit_command(config, Path(args.images), Path(args.joints),
                                      Path(args.out), options)
    return calibrate.markers_command(config, Path(args.images),
                                     Path(args.joints) if args.joints else None,
                                     Path(args.out),
                                     Path(args.preview) if args.preview else None)


def _images(args, config) -> int:
    from servo.app import images

    if args.command == "render":
        frames = 300 if args.frames is None else args.frames
        if frames < 1:
            raise images.InputError("--frames must be >= 1")
        out = Path(args.out)
        images.render_dir(config, out, frames, args.seed, not args.no_markers,
                          progress_bar("render"))
        print(f"rendered {frames} frames to {out / 'frames'}; truth in "
              f"{out / 'truth.csv'}, encoder readings in {out / 'encoders.csv'}")
        return EXIT_OK
    failed = images.estimate(config, Path(args.input), args.method, Path(args.out),
                             Path(args.encoders) if args.encoders else None,
                             Path(args.video) if args.video else None,
                             progress_bar("estimate"),
                             log=lambda *a, **k: print(*a, **k),
                             images_alone=args.no_encoders)
    print(f"estimates in {args.out}" + (f"; {failed} frames could not be read" if failed
                                         else ""))
    return EXIT_OK


def _score(args) -> int:
    from servo.app.score import main_score
    main_score(Path(args.truth), Path(args.est), args.min_area_px, args.wrong_mm,
               args.instrument, args.json)
    return EXIT_OK


# the commands by name: those that read no config, and those given the loaded one
_WITHOUT_CONFIG = {"check-config": _check_config, "replay": _replay, "report": _report,
                   "score": _score}
_WITH_CONFIG = {"render": _images, "estimate": _images, "sim": _sim, "run": _run,
                "drives-sim": _drives_sim, "bench": _bench, "ros2-config": _ros2_config}


if __name__ == "__main__":
    sys.exit(main())
