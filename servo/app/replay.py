"""``endoservo replay FILE.mcap``: the estimator re-run on a recording's camera frames.

Each recorded frame (``/camera/image``, JPEG) goes through the marker detector and the
tracker again, in recorded order, each instrument given the encoder prediction it had in
the run (``q_prior`` of its recorded ``/NAME/estimate``), with the config stored in the
recording (or ``--config``). The new estimates are compared with the recorded ones: how
often both agree on validity, and the tip difference per axis over the frames both call
valid. The frames went through JPEG (quality 90) on the way into the file, so small
differences are expected; a large one means the estimator or its config changed.
"""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import cv2
import numpy as np

from servo.config import Config, ConfigError, parse_config
from servo.errors import InputError
from servo.record.cdr import decode
from servo.record.telemetry import attachment, metadata, read_messages

from .images import ImagePipeline

__all__ = ["ReplayError", "replay"]

AXES = ("x", "y", "z")


class ReplayError(InputError):
    """A recording that cannot be replayed (one line, exit code 2)."""


def recorded_config(path: Path) -> Config:
    raw = attachment(path, "config.toml")
    if raw is None:
        raise ReplayError(f"{path}: no config.toml attached; give --config")
    try:
        return parse_config(tomllib.loads(raw.decode()), f"{path}:config.toml")
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ReplayError(f"{path}: the attached config is not TOML ({exc})") from None


def _recorded(path: Path, names: list[str]):
    """A recording's camera frames ``(stamp ns, JPEG)``, each instrument's estimates by
    capture time, whether the file is complete, and the run's start (ns)."""
    topics = {"/camera/image"} | {f"/{n}/estimate" for n in names}
    messages, complete = read_messages(path, topics)
    if not messages:
        raise ReplayError(f"{path}: no frames and no estimates recorded")
    frames: list[tuple[int, bytes]] = []
    recorded: dict[str, dict[float, dict]] = {n: {} for n in names}
    for topic, _, data, _ in messages:
        if topic == "/camera/image":
            image = decode("sensor_msgs/msg/CompressedImage", data)
            if image.format != "jpeg":
                continue
            stamp = image.header.stamp
            frames.append((stamp.sec * 1_000_000_000 + stamp.nanosec, bytes(image.data)))
        else:
            e = json.loads(data)
            recorded[topic.split("/")[1]][round(e["capture_time_s"], 6)] = e
    if not frames:
        raise ReplayError(f"{path}: no camera frames recorded (a --camera points run has "
                          "none)")
    meta = metadata(path) or {}
    if "start_ns" not in meta:
        raise ReplayError(f"{path}: no endoservo metadata (start_ns): not a recording of "
                          "this program")
    return frames, recorded, complete, int(meta["start_ns"])


def replay(path: Path, config: Config | None = None, progress=None) -> dict:
    path = Path(path)
    if not path.is_file():
        raise ReplayError(f"{path}: no such file")
    with open(path, "rb") as f:
        if f.read(8) != b"\x89MCAP0\r\n":
            raise ReplayError(f"{path}: not an MCAP file")
    try:
        config = config or recorded_config(path)
    except ConfigError as exc:
        raise ReplayError(f"{path}: the attached config is invalid ({exc.errors[0]}); give "
                          "--config") from None
    names = [g.name for g in config.instruments]
    frames, recorded, complete, start_ns = _recorded(path, names)
    pipeline = ImagePipeline(config, "marker", acquire=False)
    diffs: dict[str, list[np.ndarray]] = {n: [] for n in names}
    agree: dict[str, list[bool]] = {n: [] for n in names}
    replayed = 0
    for k, (stamp_ns, jpeg) in enumerate(frames):
        capture = round((stamp_ns - start_ns) / 1e9, 6)
        rec = [r for n in names if (r := recorded[n].get(capture)) is not None]
        if len(rec) != len(names):
            continue  # the run ended (or was cut) before this frame's estimate
        image = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
        if image is None:
            raise ReplayError(f"{path}: frame {k} is not a readable JPEG")
        priors = [np.array([np.nan if v is None else v for v in r["q_prior"]], float)
                  for r in rec]
        estimates = pipeline.step(image, priors, capture)
        replayed += 1
        for n, r, e in zip(names, rec, estimates, strict=True):
            agree[n].append(bool(r["valid"]) == bool(e.valid))
            if r["valid"] and e.valid:
                diffs[n].append(e.p_cam_tip - np.array(r["tip_mm"], float))
        if progress:
            progress(k + 1, len(frames))
    out = {"file": str(path), "complete": complete, "frames": len(frames),
           "replayed": replayed, "instruments": {}}
    for n in names:
        d = np.array(diffs[n]).reshape(-1, 3)
        out["instruments"][n] = {
            "validity_agreement": float(np.mean(agree[n])) if agree[n] else float("nan"),
            "both_valid": len(d),
            "tip_difference_rms_mm": dict(zip(AXES, np.sqrt(np.mean(d ** 2, axis=0)).tolist()
                                              if len(d) else [float("nan")] * 3, strict=True)),
            "tip_difference_max_mm": float(np.max(np.linalg.norm(d, axis=1))) if len(d)
            else float("nan")}
    return out


def print_result(r: dict) -> None:
    cut = "" if r["complete"] else " (cut short: read up to where it ends)"
    print(f"replayed {r['replayed']} of {r['frames']} recorded frames of {r['file']}{cut}")
    print(f"\n{'instrument':<12}{'validity agrees':>16}{'both valid':>12}"
          f"{'tip difference RMS x / y / z [mm]':>36}{'max [mm]':>10}")
    for n, v in r["instruments"].items():
        d = v["tip_difference_rms_mm"]
        print(f"{n:<12}{100 * v['validity_agreement']:>15.1f}%{v['both_valid']:>12d}"
              f"{d['x']:>16.4f}{d['y']:>10.4f}{d['z']:>10.4f}{v['tip_difference_max_mm']:>10.3f}")
