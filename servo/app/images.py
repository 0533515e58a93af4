"""Images in, estimates out: ``endoservo render`` and ``endoservo estimate``.

``render`` writes what a recording of the platform holds: ``frames/frame_000000.png ...``,
``encoders.csv`` (the joints the motors report, which differ from the truth by backlash),
``truth.csv`` (what only the simulation knows) and the config used. ``estimate`` reads an
image folder (sorted PNG/JPEG) or a video and the encoder readings when there are any, and
writes one row per frame and instrument. It never reads ``truth.csv``.
"""

from __future__ import annotations

import csv
import logging
import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from drivers.camera.base import image_size
from drivers.sim.camera import FPS, EndoscopeRenderer, RenderSettings
from drivers.sim.camera_error import true_intrinsics
from drivers.sim.shape import ShapeMismatch, TrueShape  # noqa: F401  (re-exported)
from estimator import InstrumentModel, make_camera, solve_tip
from estimator.camera import CameraIntrinsics
from servo.app.annotate import annotate
from servo.app.pipeline import METHODS, ImagePipeline  # noqa: F401  (re-exported)
from servo.config import Config, format_config
from servo.errors import InputError  # the image commands' own, re-exported

ESTIMATE_COLUMNS = ("frame", "time_s", "instrument", "valid", "q1_mm", "q2_rad", "q3_rad",
                    "tip_x_mm", "tip_y_mm", "tip_z_mm", "tip_std_x_mm", "tip_std_y_mm",
                    "tip_std_z_mm", "residual_px", "markers_used", "tip_cov_xy_mm2",
                    "tip_cov_xz_mm2", "tip_cov_yz_mm2", "reason")


# -- simulated sequences ---------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Sequence:
    q_true: list[np.ndarray]  # per instrument (N, 3)
    q_encoder: list[np.ndarray]  # per instrument (N, 3)

    @property
    def frames(self) -> int:
        return len(self.q_true[0])


def workspace_trajectory(rng: np.random.Generator, model: InstrumentModel, frames: int,
                         fps: float = FPS) -> np.ndarray:
    """Joints (N, 3) of a tip that moves as a surgeon moves it: smoothly (three sinusoids per
    axis, 0.03-0.15 Hz, 5 / 4 / 4 mm) around a point in front of the camera, the bend turned
    toward the optical axis; the joints from the tip IK, frame by frame on the nearest
    branch."""
    g = model.geometry
    toward_axis = -math.copysign(1.0, float(g.T_cam_exit[0, 3]) or 1.0)
    q = np.array([6.0, 0.7 * toward_axis, 0.9 * toward_axis])
    centre = model.tip(q)
    t = np.arange(frames) / fps
    path = np.tile(centre, (frames, 1))
    for axis, amplitude in enumerate((5.0, 4.0, 4.0)):
        f = rng.uniform(0.03, 0.15, 3)
        phase = rng.uniform(0, 2 * np.pi, 3)
        w = rng.dirichlet(np.ones(3))
        path[:, axis] += amplitude * (w * np.sin(2 * np.pi * f * t[:, None] + phase)).sum(1)
    out = np.empty((frames, 3))
    for k in range(frames):
        result = solve_tip(model, path[k], q)
        q = result.q  # the nearest reachable pose when the path leaves the workspace
        out[k] = q
    return out


def make_sequence(config: Config, frames: int, seed: int) -> Sequence:
    """Seeded teleoperation-like motion of every instrument (`workspace_trajectory`) and the
    encoder readings: the truth plus a slowly varying backlash error of the configured
    spread."""
    rng = np.random.default_rng(seed)
    q_true, q_enc = [], []
    std = np.asarray(config.tracker.prior_std)
    a = math.exp(-1.0 / FPS)
    for g in config.instruments:
        q = workspace_trajectory(rng, InstrumentModel(g), frames)
        err = np.empty_like(q)
        err[0] = rng.normal(0, std)
        for k in range(1, frames):
            err[k] = a * err[k - 1] + math.sqrt(1 - a * a) * rng.normal(0, std)
        q_true.append(q)
        q_enc.append(q + err)
    return Sequence(q_true, q_enc)


def true_shapes(config: Config, seed: int,
                mismatch: ShapeMismatch | None = None) -> list[TrueShape]:
    """The instruments' true shapes the renderer of ``seed`` draws."""
    rng = np.random.default_rng(seed + 7919)
    return [TrueShape(g, mismatch or config.shape, rng) for g in config.instruments]


def make_renderer(config: Config, seed: int, markers: bool = True,
                  mismatch: ShapeMismatch | None = None,
                  camera: CameraIntrinsics | None = None,
                  settings: RenderSettings | None = None) -> EndoscopeRenderer:
    """The simulated endoscope of ``seed``: the true shapes through ``camera``, by default
    the world's (the config's with its ``[sim.camera]`` error, `true_camera`)."""
    shapes = true_shapes(config, seed, mismatch)
    settings = settings or RenderSettings()
    if not markers:
        settings = RenderSettings(**{**settings.__dict__, "markers": False})
    return EndoscopeRenderer(make_camera(camera or true_camera(config, seed)), shapes,
                             list(config.markers), settings, seed)


def true_camera(config: Config, seed: int) -> CameraIntrinsics:
    """The camera the simulated world of ``seed`` has (the estimator has ``config.camera``)."""
    return true_intrinsics(config.camera, config.camera_error, seed)


def render_dir(config: Config, out: Path, frames: int, seed: int, markers: bool = True,
               progress=None) -> None:
    frames_dir = out / "frames"
    frames_dir.mkdir(parents=True, exist_ok=True)
    seq = make_sequence(config, frames, seed)
    renderer = make_renderer(config, seed, markers)
    names = [g.name for g in config.instruments]
    with open(out / "truth.csv", "w", newline="") as tf, \
            open(out / "encoders.csv", "w", newline="") as ef:
        truth = csv.writer(tf)
        enc = csv.writer(ef)
        truth.writerow(["frame", "time_s", "instrument", "q1_mm", "q2_rad", "q3_rad"]
                       + [f"{p}_{a}_mm" for p in "ABC" for a in "xyz"]
                       + [f"{p}_{a}_px" for p in "ABC" for a in "uv"]
                       + [f"{p}_visible" for p in "ABC"])
        enc.writerow(["frame", "time_s", "instrument", "q1_mm", "q2_rad", "q3_rad"])
        for k in range(frames):
            image, truths = renderer.render([q[k] for q in seq.q_true], k)
            cv2.imwrite(str(frames_dir / f"frame_{k:06d}.png"), image)
            t = k / FPS
            for i, tr in enumerate(truths):
                assert tr.visible is not None  # rendered with its visibility
                truth.writerow([k, f"{t:.6f}", tr.name, *_fmt(tr.q),
                                *_fmt(tr.p_cam_points.ravel()), *_fmt(tr.pixels.ravel()),
                                *(int(v) for v in tr.visible)])
                enc.writerow([k, f"{t:.6f}", names[i], *_fmt(seq.q_encoder[i][k])])
            if progress:
                progress(k + 1, frames)
    (out / "config.toml").write_text(format_config(config))


def _fmt(values) -> list[str]:
    return [f"{float(v):.6f}" if math.isfinite(v) else "nan" for v in values]


# -- reading -------------------------------------------------------------------------------
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


VIDEO_GIVE_UP_FRAMES = 300  # failed reads in a row that end a video (10 s at 30 fps)


def open_frames(path: Path, size: tuple[int, int]) -> tuple[int, Iterator]:
    """(frame count, iterator of (index, image or error text)). ``size`` = (width, height)."""
    if path.is_dir():
        root = path / "frames" if (path / "frames").is_dir() else path
        files = sorted(p for p in root.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not files:
            raise InputError(f"{path}: no PNG or JPEG images")

        def from_files():
            for k, f in enumerate(files):
                header = header_size(f)  # a wrong size is refused before it is decoded
                if header is not None and header != size:
                    yield k, f"{f.name}: {header[0]}x{header[1]}, the camera is " \
                             f"{size[0]}x{size[1]}"
                    continue
                image = cv2.imread(str(f), cv2.IMREAD_COLOR)
                yield k, _check(image, size, f.name)
        return len(files), from_files()
    if not path.is_file():
        raise InputError(f"{path}: no such file or folder")
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise InputError(f"{path}: cannot open as a video")
    count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    ok, first = cap.read()
    if not ok:
        raise InputError(f"{path}: no readable frame (corrupt or empty video)")

    return max(count, 1), _video_frames(cap, first, count, size, path)


def _video_frames(cap, first: np.ndarray, count: int, size: tuple[int, int], path: Path):
    """A video's frames as `open_frames` gives them. A corrupt stretch fails its reads and
    OpenCV may read again after it: reads go on up to the count the container gives, each
    failure before a good frame an invalid frame; a run of `VIDEO_GIVE_UP_FRAMES` failures
    ends it (the count was too high), and fewer frames decoded than counted is warned of."""
    k, image = 0, first
    pending: list[int] = []  # failed reads not yet known to lie inside the video
    decoded = 0
    while True:
        if image is None:
            pending.append(k)
        else:
            for j in pending:
                yield j, f"frame {j}: could not be decoded"
            pending = []
            decoded += 1
            yield k, _check(image, size, f"frame {k}")
        k += 1
        if len(pending) >= VIDEO_GIVE_UP_FRAMES:
            break
        ok, image = cap.read()
        image = image if ok else None
        if image is None and k >= count:
            break
    cap.release()
    if count > 0 and decoded < count:
        logging.getLogger("endoservo.estimate").warning(
            "%s: %d frames decoded of the %d the video says it has", path, decoded, count)


def header_size(path: Path) -> tuple[int, int] | None:
    """(width, height) from an image file's header without decoding it (`image_size`)."""
    try:
        with open(path, "rb") as f:
            return image_size(f.read(1 << 16))  # the frame header comes early
    except OSError:
        return None


def _check(image, size, name):
    if image is None:
        return f"{name}: unreadable or truncated image"
    if (image.shape[1], image.shape[0]) != size:
        return f"{name}: {image.shape[1]}x{image.shape[0]}, the camera is {size[0]}x{size[1]}"
    return image


def read_encoders(path: Path, names: list[str]) -> dict[tuple[int, str], np.ndarray]:
    out = {}
    try:
        with open(path, newline="") as f:
            for row in csv.DictReader(f):
                out[(int(row["frame"]), row["instrument"])] = np.array(
                    [float(row["q1_mm"]), float(row["q2_rad"]), float(row["q3_rad"])])
    except (OSError, KeyError, ValueError) as exc:
        raise InputError(f"{path}: unreadable encoder log: {exc}") from None
    unknown = {n for _, n in out} - set(names)
    if unknown:
        raise InputError(f"{path}: instruments {sorted(unknown)} are not in the config")
    return out


def estimate(config: Config, source: Path, method: str, out: Path, encoders: Path | None,
             video: Path | None, progress=None, log=print, images_alone: bool = False) -> int:
    for flag, path in (("--out", out), ("--video", video)):  # before any work
        if path is not None and (problem := _output_file_problem(path)):
            raise InputError(f"{flag} {path}: {problem}")
    pipeline = ImagePipeline(config, method)
    size = (config.camera.width_px, config.camera.height_px)
    count, frames = open_frames(source, size)
    names = [g.name for g in config.instruments]
    if images_alone and encoders is not None:
        raise InputError("--no-encoders and --encoders exclude each other")
    if encoders is None and not images_alone and source.is_dir() and \
            (source / "encoders.csv").is_file():
        encoders = source / "encoders.csv"
    readings = read_encoders(encoders, names) if encoders else {}
    writer = None
    if video is not None:
        writer = cv2.VideoWriter(str(video), cv2.VideoWriter.fourcc(*"mp4v"), FPS, size)
        if not writer.isOpened():
            raise InputError(f"--video {video}: cannot be written (mp4v)")
    failed = 0
    with open(out, "w", newline="") as f:
        rows = csv.writer(f)
        rows.writerow(ESTIMATE_COLUMNS)
        for k, image in frames:
            t = k / FPS
            q_enc = [readings.get((k, n)) for n in names]
            if isinstance(image, str):
                failed += 1
                logging.getLogger("endoservo.estimate").warning(
                    "frame %d: %s; written as invalid", k, image)
                for n in names:
                    rows.writerow([k, f"{t:.6f}", n, 0] + ["nan"] * 10 + [""]
                                  + ["nan"] * 3 + [f"frame not read: {image}"])
                continue
            estimates = pipeline.step(image, q_enc, t)
            for n, e in zip(names, estimates, strict=True):
                std = e.tip_std_mm
                rows.writerow([k, f"{t:.6f}", n, int(e.valid), *_fmt(e.q), *_fmt(e.p_cam_tip),
                               *_fmt(std), f"{e.residual_px:.4f}", e.points_used,
                               *(f"{v:.6g}" for v in e.cov_tip[[0, 0, 1], [1, 2, 2]]),
                               e.reason.value])
            if writer is not None:
                writer.write(annotate(image, pipeline, estimates))
            if progress:
                progress(k + 1, count)
    if writer is not None:
        writer.release()
    return failed


def _output_file_problem(path: Path) -> str | None:
    """Why a file cannot be written at ``path`` (its folder is not made), or None."""
    if path.is_dir():
        return "is a folder; give a file's path"
    if not path.parent.is_dir():
        return f"its folder {path.parent} does not exist"
    return None
