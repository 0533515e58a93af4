"""``endoservo``'s arguments: every subcommand and its options, each value's type checked
where argparse can say so in one line."""

from __future__ import annotations

import argparse

from servo.record.live import LIVE_PORT

__all__ = ["SCRIPT_HELP", "parser"]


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


def _beyond_one_machine(command, needs: str) -> None:
    """``--live`` and ``--ros2`` (docs/ros2.md), for ``sim`` and ``run``."""
    command.add_argument("--live", nargs="?", const=LIVE_PORT, default=None, type=_port,
                         metavar="PORT", help="a Foxglove WebSocket server on 127.0.0.1:PORT "
                         f"(default {LIVE_PORT}; 0: any free one) serving the recording's "
                         f"channels as the run goes on{needs}")
    command.add_argument("--ros2", action="store_true",
                         help=f"a ROS 2 peer over DDS ([ros2] in the config{needs})")


SCRIPT_HELP = ("teleop script: eight (default: figure-eight and steps), circle, steps, or a CSV "
               "file (time_s, instrument, x_mm/y_mm/z_mm or dx_mm/dy_mm/dz_mm)")


def parser() -> argparse.ArgumentParser:
    """Every subcommand and its options (``endoservo --help``)."""
    parser = argparse.ArgumentParser(
        prog="endoservo",
        description="Visual servoing of flexible endoscopic instruments.")
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("-v", "--verbose", action="store_true",
                        help="debug messages with time and source, tracebacks")
    common.add_argument("-q", "--quiet", action="store_true",
                        help="warnings and errors only, no progress bars")
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser = _with_parents(sub.add_parser, common)  # type: ignore[method-assign]
    check = sub.add_parser("check-config", help="validate a config and print it resolved")
    check.add_argument("file", help="TOML config file")
    ros2 = sub.add_parser("ros2-config", help="the Cyclone DDS configuration of the ROS 2 "
                          "peer, for a node on this machine: CYCLONEDDS_URI=$(endoservo "
                          "ros2-config)")
    ros2.add_argument("--config", default=None)
    bench = sub.add_parser("bench", help="benchmarks that print their figures")
    bench.add_argument("what", choices=["estimator", "can", "images", "servo", "calibration",
                                        "faults", "hil", "teleop"])
    bench.add_argument("--config", default=None,
                       help="TOML config (default: the embedded configs/sim.toml)")
    bench.add_argument("--json", action="store_true", help="print one JSON object")
    bench.add_argument("--frames", type=int, default=None,
                       help="estimator: frames per instrument (default 2000, at least 100); "
                            "images: frames per sequence (default 300, at least 300)")
    bench.add_argument("--seed", type=_seed, default=0)
    bench.add_argument("--no-encoders", action="store_true",
                       help="images: the estimator on the images alone, without the encoder "
                            "readings")
    bench.add_argument("--looks", type=int, default=None,
                       help="images: the realistic scene also in this many looks of the "
                            "family (tissue, metal, light, sensor, JPEG, instrument size; "
                            "default 4, 0 for none)")
    sim = sub.add_parser("sim", help="the closed loop in simulation (the main job)")
    sim.add_argument("--config", default=None)
    sim.add_argument("--duration-s", type=float, default=None,
                     help="simulated seconds (default: the teleop script, about 21 s)")
    sim.add_argument("--out", default="out/sim", help="folder for report.json and telemetry")
    sim.add_argument("--realtime", action="store_true", help="pace the loop by the wall clock")
    sim.add_argument("--law", choices=["image", "ibvs", "tip"], default=None,
                     help="the servo law (default: the config's [servo] law)")
    sim.add_argument("--camera", choices=["render", "points"], default="render")
    sim.add_argument("--no-baseline", action="store_true",
                     help="skip the open-loop run (camera feedback off)")
    sim.add_argument("--seed", type=_seed, default=0)
    sim.add_argument("--script", default="eight", help=SCRIPT_HELP)
    sim.add_argument("--teleop", choices=["script", "udp", "ros2"], default="script",
                     help="udp: JSON datagrams on 127.0.0.1; ros2: /NAME/tip_command over DDS "
                          "(implies --ros2); both need --realtime")
    _beyond_one_machine(sim, "; needs --realtime")
    sim.add_argument("--udp-port", type=_port, default=0, help="0: any free port")
    sim.add_argument("--no-record", action="store_true",
                     help="skip telemetry.mcap, can.log and annotated.mp4 (the report, CSVs "
                          "and plots are still written): a faster run")
    sim.add_argument("--can-log", default="can.log", metavar="NAME",
                     help="the CAN log's file name in --out; its extension picks python-can's "
                          "writer: .log (candump -L), .asc, .blf, .csv, .trc, .txt")
    sim.add_argument("--bus", choices=["direct", "virtual"], default="direct",
                     help="the simulated drives' CAN bus: direct (synchronous, default) or "
                          "python-can's threaded virtual bus; same frames, same results")
    run = sub.add_parser("run", help="the controller in real time on the configured bus")
    run.add_argument("--config", default=None, help="e.g. configs/hil.toml")
    run.add_argument("--duration-s", type=float, default=30.0)
    run.add_argument("--out", default="out/run")
    run.add_argument("--teleop", choices=["script", "udp", "ros2"], default="script",
                     help="ros2: /NAME/tip_command over DDS (implies --ros2)")
    _beyond_one_machine(run, "")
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
    csub.add_parser = _with_parents(csub.add_parser, common)  # type: ignore[method-assign]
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
    est.add_argument("--no-encoders", action="store_true",
                     help="images alone, even with encoders.csv beside them")
    est.add_argument("--video", default=None, help="annotated mp4 of the estimates")
    score = sub.add_parser("score", help="tip estimates against ground truth: accuracy, "
                                         "valid share, confident errors, consistency")
    score.add_argument("--truth", required=True,
                       help="truth CSV (endoservo render's truth.csv, or one instrument's "
                            "with Cx_mm,Cy_mm,Cz_mm, A_visible..., A_area_px...)")
    score.add_argument("--est", required=True,
                       help="estimate CSV (endoservo estimate's, or frame,valid,tip_x_mm,"
                            "tip_y_mm,tip_z_mm[,tip_std_x_mm,...])")
    score.add_argument("--min-area-px", type=float, default=0.0,
                       help="a band counts as visible only with at least this many pixels "
                            "in view (where the truth gives areas)")
    score.add_argument("--wrong-mm", type=float, default=5.0,
                       help="a valid estimate further than this from the truth is counted "
                            "as confidently wrong (default 5)")
    score.add_argument("--instrument", default=None,
                       help="the instrument to score when only one side names several")
    score.add_argument("--json", action="store_true", help="one JSON object on stdout")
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
