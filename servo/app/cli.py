"""``endoservo``: the command line.

Exit codes: 0 ok, 2 bad input (config, arguments, a drive that cannot be brought up),
3 fault during a run.
"""

from __future__ import annotations

import argparse
import sys

from drivers.can.errors import CanError
from drivers.teleop.scripted import ScriptError

from .config import ConfigError, format_config, load_config

EXIT_OK, EXIT_BAD_INPUT = 0, 2
SCRIPT_HELP = ("teleop script: eight (default: figure-eight and steps), circle, steps, or a CSV "
               "file (time_s, instrument, x_mm/y_mm/z_mm or dx_mm/dy_mm/dz_mm)")


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="endoservo",
        description="Visual servoing of flexible endoscopic instruments.")
    sub = parser.add_subparsers(dest="command", required=True)
    check = sub.add_parser("check-config", help="validate a config and print it resolved")
    check.add_argument("file", help="TOML config file")
    bench = sub.add_parser("bench", help="benchmarks that print their figures")
    bench.add_argument("what", choices=["estimator", "can", "images", "servo"])
    bench.add_argument("--config", default=None,
                       help="TOML config (default: the embedded configs/sim.toml)")
    bench.add_argument("--json", action="store_true", help="print one JSON object")
    bench.add_argument("--frames", type=int, default=2000,
                       help="frames per instrument (default 2000)")
    bench.add_argument("--seed", type=int, default=0)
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
    sim.add_argument("--seed", type=int, default=0)
    sim.add_argument("--script", default="eight", help=SCRIPT_HELP)
    sim.add_argument("--teleop", choices=["script", "udp"], default="script",
                     help="udp: JSON datagrams on 127.0.0.1 (needs --realtime)")
    sim.add_argument("--udp-port", type=int, default=0, help="0: any free port")
    sim.add_argument("--bus", choices=["direct", "virtual"], default="direct",
                     help="the simulated drives' CAN bus: direct (synchronous, default) or "
                          "python-can's threaded virtual bus; same frames, same results")
    run = sub.add_parser("run", help="the controller in real time on the configured bus")
    run.add_argument("--config", default=None, help="e.g. configs/hil.toml")
    run.add_argument("--duration-s", type=float, default=30.0)
    run.add_argument("--out", default="out/run")
    run.add_argument("--teleop", choices=["script", "udp"], default="script")
    run.add_argument("--udp-port", type=int, default=0, help="0: any free port")
    run.add_argument("--script", default="eight", help=SCRIPT_HELP + " (with --teleop script)")
    render = sub.add_parser("render", help="render a simulated endoscope sequence")
    render.add_argument("--config", default=None)
    render.add_argument("--out", required=True, help="output folder")
    render.add_argument("--frames", type=int, default=300)
    render.add_argument("--seed", type=int, default=0)
    render.add_argument("--no-markers", action="store_true", help="instruments without bands")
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
    return parser


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.command == "check-config":
            print(format_config(load_config(args.file)), end="")
            return EXIT_OK
        config = load_config(args.config)
        if args.command in ("render", "estimate"):
            return _images(args, config)
        if args.command == "sim":
            from pathlib import Path

            from servo.law import LawKind

            from . import sim
            from .images import progress_bar

            if args.duration_s is not None and not args.duration_s > 0:
                print("endoservo: --duration-s must be > 0", file=sys.stderr)
                return EXIT_BAD_INPUT
            opts = sim.SimOptions(duration_s=args.duration_s, realtime=args.realtime,
                                  law=LawKind(args.law), camera=args.camera,
                                  baseline=not args.no_baseline, seed=args.seed,
                                  script=args.script, teleop=args.teleop,
                                  udp_port=args.udp_port, bus=args.bus)
            try:
                return sim.main(config, opts, Path(args.out), progress_bar("sim"))
            except sim.SimInputError as exc:
                print(f"endoservo: {exc}", file=sys.stderr)
                return EXIT_BAD_INPUT
        if args.command == "bench" and args.what == "servo":
            from . import bench_servo

            return bench_servo.main(config, args.json)
        if args.command == "bench" and args.what == "images":
            from . import bench_images

            return bench_images.main(config, args.json, args.seed)
        if args.command == "run":
            from pathlib import Path

            from . import run

            if not args.duration_s > 0:
                print("endoservo: --duration-s must be > 0", file=sys.stderr)
                return EXIT_BAD_INPUT
            return run.main(config, args.duration_s, Path(args.out), args.teleop,
                            args.udp_port, args.script)
        if args.command == "drives-sim":
            from . import drives_sim

            return drives_sim.main(config, args.start_server, args.log)
        if args.command == "bench" and args.what == "can":
            from . import bench_can

            return bench_can.main(config, args.json)
        if args.command == "bench":
            from . import bench_estimator

            if args.frames < 100:
                print("endoservo: --frames must be >= 100", file=sys.stderr)
                return EXIT_BAD_INPUT
            return bench_estimator.main(config, args.json, args.frames, args.seed)
    except ConfigError as exc:
        for line in exc.errors:
            print(line, file=sys.stderr)
        return EXIT_BAD_INPUT
    except CanError as exc:  # DriveSetupError included: nothing was enabled
        print(f"endoservo: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except ScriptError as exc:
        print(f"endoservo: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    return EXIT_OK


def _images(args, config) -> int:
    from pathlib import Path

    from . import images

    try:
        if args.command == "render":
            if args.frames < 1:
                raise images.InputError("--frames must be >= 1")
            out = Path(args.out)
            images.render_dir(config, out, args.frames, args.seed, not args.no_markers,
                              images.progress_bar("render"))
            print(f"rendered {args.frames} frames to {out / 'frames'}; truth in "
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
    except images.InputError as exc:
        print(f"endoservo: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT


if __name__ == "__main__":
    sys.exit(main())
