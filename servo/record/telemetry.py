"""Telemetry of a run in MCAP: what the camera saw, what the estimator believed, what the
motors did, and when the supervisor stepped in.

ROS 2 message types in CDR (MCAP's ``ros2`` profile, what ``ros2 bag`` writes), so Foxglove
and PlotJuggler show them with no plugin:

==============================  ============================================  =============
topic                           type                                          rate
==============================  ============================================  =============
``/joints/demand``              sensor_msgs/msg/JointState (all; m, rad)      every cycle
``/joints/actual``              sensor_msgs/msg/JointState                    every cycle
``/NAME/teleop_target``         geometry_msgs/msg/PointStamped (C0, m)        every cycle
``/NAME/tip_true``              geometry_msgs/msg/PointStamped (simulation)   every cycle
``/NAME/estimate/tip``          geometry_msgs/msg/PoseWithCovarianceStamped   each estimate
                                (m, m²)
``/NAME/supervisor``            std_msgs/msg/String (the state)               on change
``/tf_static``                  tf2_msgs/msg/TFMessage (each channel exit      once
                                ``NAME_channel_exit`` in the optical frame)
``/rosout``                     rcl_interfaces/msg/Log (transitions, faults)  on event
``/camera/image``               sensor_msgs/msg/CompressedImage (JPEG)        each frame
``/camera/annotated``           sensor_msgs/msg/CompressedImage (overlay)     each estimate
``/NAME/estimate``              JSON: q, its covariance, validity, prior      each estimate
==============================  ============================================  =============

The ROS messages are in ROS's units (REP 103: metres, radians), so that Foxglove and
PlotJuggler show true distances; positions are in the endoscope camera's optical frame
(``endoscope_optical``: C0, x right, y down, z along the view). The JSON estimates keep the
program's own units (their fields say so: ``tip_mm``). Message stamps and log times are the
run's clock from ``start_ns`` (wall-clock epoch at the start, so a simulated run has a date
too); an estimate is stamped with its capture time and logged when it was processed. The
config of the run is stored as an attachment and its summary as metadata.

The file is chunked (zstd) and flushed at least every ``flush_period_s`` of wall time, so a
crash of the writer loses at most that much; `read_messages` reads a file cut short. (A run
that dies leaves its writer process to finish the file: `servo.record.recording`.)
"""

from __future__ import annotations

import json
import math
import struct
import time
from pathlib import Path

import cv2
import numpy as np
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader
from mcap.writer import CompressionType, Writer

from estimator.estimate import LearntModel
from servo.errors import WorkerError
from servo.record.cdr import SCHEMAS, encode, header, joint_state_template, point_template, stamp
from servo.record.live import LiveView, Tap
from servo.ros2.peer import CAMERA_FRAME, exit_transforms, si_joints

__all__ = ["JOINTS", "Recorder", "attachment", "metadata",
           "read_messages"]

JOINTS = ("insertion", "roll", "bending")
_LEVEL = {"info": 20, "warn": 30, "error": 40}
_ESTIMATE_SCHEMA = {
    "type": "object", "title": "endoservo.Estimate",
    "properties": {
        "capture_time_s": {"type": "number"}, "frame": {"type": "integer"},
        "valid": {"type": "boolean"},
        "reason": {"type": "string"}, "residual_px": {"type": "number"},
        "q": {"type": "array", "items": {"type": "number"}},
        "cov_q": {"type": "array", "items": {"type": "number"}},
        "q_prior": {"type": "array", "items": {"type": "number"}},
        "pixels": {"type": "array", "items": {"type": "number"}},
        "sigma_px": {"type": "array", "items": {"type": "number"}},
        "tip_mm": {"type": "array", "items": {"type": "number"}},
        "cov_tip": {"type": "array", "items": {"type": "number"}},
        "model": {"type": "object", "description": "what the tracker learnt of its model: "
                  "per parameter its value, std and whether it is pinned at its bound"}}}


class Recorder:
    """Writes one run's telemetry to ``path``; ``close()`` (or the context) finishes it.

    It writes in the caller's thread. A run's loop does not call it: `RunRecording`
    (``servo/record/recording.py``) runs it in a process of its own and feeds it batches."""

    def __init__(self, path: Path, names: list[str], config_text: str = "",
                 metadata: dict | None = None, flush_period_s: float = 0.5,
                 jpeg_quality: int = 90, start_ns: int | None = None,
                 live: LiveView | None = None, exits: dict[str, list] | None = None) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.names = list(names)
        self.start_ns = time.time_ns() if start_ns is None else start_ns
        self.flush_period_s = flush_period_s
        self._jpeg = [int(cv2.IMWRITE_JPEG_QUALITY), int(jpeg_quality)]
        self._file = open(self.path, "wb")  # noqa: SIM115 -- held open until close()
        self._mcap = Writer(self._file, compression=CompressionType.ZSTD)
        self._mcap.start(profile="ros2", library="endoservo")
        # with a live view, what is written is also served (`live`)
        w = self._writer = self._mcap if live is None else Tap(self._mcap, live)
        self.live = live
        ids = {t: w.register_schema(t, "ros2msg", text.encode()) for t, text in SCHEMAS.items()}
        json_id = w.register_schema("endoservo.Estimate", "jsonschema",
                                    json.dumps(_ESTIMATE_SCHEMA).encode())

        def channel(topic: str, type_: str) -> int:
            if type_ == "endoservo.Estimate":
                return w.register_channel(topic, "json", json_id)
            return w.register_channel(topic, "cdr", ids[type_])

        self._demand = channel("/joints/demand", "sensor_msgs/msg/JointState")
        self._actual = channel("/joints/actual", "sensor_msgs/msg/JointState")
        self._image = channel("/camera/image", "sensor_msgs/msg/CompressedImage")
        self._annotated = channel("/camera/annotated", "sensor_msgs/msg/CompressedImage")
        self._log = channel("/rosout", "rcl_interfaces/msg/Log")
        point = "geometry_msgs/msg/PointStamped"
        pose = "geometry_msgs/msg/PoseWithCovarianceStamped"
        self._target = [channel(f"/{n}/teleop_target", point) for n in self.names]
        self._true = [channel(f"/{n}/tip_true", point) for n in self.names]
        self._tip = [channel(f"/{n}/estimate/tip", pose) for n in self.names]
        self._estimate = [channel(f"/{n}/estimate", "endoservo.Estimate") for n in self.names]
        self._state = [channel(f"/{n}/supervisor", "std_msgs/msg/String") for n in self.names]
        joint_names = [f"{n}/{j}" for n in self.names for j in JOINTS]
        self._joints = joint_state_template(joint_names)
        self._point = point_template(CAMERA_FRAME)
        self._last_state: list[str | None] = [None] * len(self.names)
        self._seq = 0
        if config_text:
            w.add_attachment(self.start_ns, self.start_ns, "config.toml", "application/toml",
                             config_text.encode())
        # the clock's origin: stamps are start_ns + run time, and replay needs it back
        w.add_metadata("endoservo", {"start_ns": str(self.start_ns),
                                     **{k: str(v) for k, v in (metadata or {}).items()}})
        if exits:  # the channel exits in the optical frame, once (`exit_transforms`)
            tf = channel("/tf_static", "tf2_msgs/msg/TFMessage")
            w.add_message(tf, self.start_ns, encode("tf2_msgs/msg/TFMessage", {"transforms": [
                {"header": header(self.start_ns, CAMERA_FRAME),
                 "child_frame_id": x["child_frame_id"],
                 "transform": {"translation": dict(zip("xyz", x["translation"], strict=True)),
                               "rotation": dict(zip("xyzw", x["rotation"], strict=True))}}
                for x in exit_transforms(exits)]}), self.start_ns, self._next())
        self._last_flush = time.monotonic()
        self.closed = False

    # -- the caller's side: cheap copies onto the queue ------------------------------------
    def cycle(self, t_s: float, demand: np.ndarray, actual: np.ndarray,
              targets: list[np.ndarray | None], true_tips: list[np.ndarray] | None = None
              ) -> None:
        """``demand``/``actual`` (instruments, 3) joints; each instrument's teleop target in
        C0 (None: not heard yet) and, in simulation, its true tip."""
        self._put(self._write_cycle, t_s, demand.ravel().tolist(), actual.ravel().tolist(),
                  [None if p is None else tuple(p) for p in targets],
                  None if true_tips is None else [tuple(p) for p in true_tips])

    def state(self, t_s: float, i: int, state: str, why: str = "") -> None:
        """The supervisor state of instrument i; recorded (and logged) when it changes."""
        if state != self._last_state[i]:
            before = self._last_state[i]
            self._last_state[i] = state
            self._put(self._write_state, t_s, i, state, before, why)

    def supervisors(self, t_s: float, supervisors) -> None:
        """Each instrument's `Supervisor`, in instrument order: its state when it changes,
        with the reason of its last transition."""
        for i, sup in enumerate(supervisors):
            self.state(t_s, i, sup.state.value, sup.transitions[-1][3] if sup.transitions
                       else "")

    def event(self, t_s: float, level: str, name: str, text: str) -> None:
        """A line in ``/rosout``: ``level`` info, warn or error."""
        if level not in _LEVEL:
            raise ValueError(f"level {level!r}: expected one of {list(_LEVEL)}")
        self._put(self._write_event, t_s, level, name, text)

    def image(self, t_s: float, image: np.ndarray, annotated: bool = False) -> None:
        """A BGR frame, JPEG-encoded on the writer's thread: the camera's (for replay) or
        the overlay's. The array is handed over: the caller must not change it after."""
        self._put(self._write_image, t_s, image, annotated)

    def image_jpeg(self, t_s: float, jpeg: bytes, annotated: bool = False) -> None:
        """A frame already JPEG-encoded (by the camera's worker process)."""
        self._put(self._write_jpeg, t_s, bytes(jpeg), annotated)

    def estimate(self, t_s: float, i: int, e, q_prior: np.ndarray, pixels: np.ndarray,
                 sigma_px: np.ndarray, frame: int = -1) -> None:
        """Instrument i's `PoseEstimate` ``e``, processed at ``t_s``, captured at its own
        ``time_s``, with the encoder prediction it was given, the detected points and the
        camera's frame index (-1: none)."""
        self.estimate_fields(t_s, i, float(e.time_s), bool(e.valid), e.reason.value,
                             float(e.residual_px), np.array(e.q), np.array(e.cov_q),
                             np.array(e.p_cam_tip), np.array(e.cov_tip),
                             np.array(q_prior, float), np.array(pixels, float),
                             np.array(sigma_px, float), int(frame),
                             None if e.model is None else e.model.flat())

    def estimate_fields(self, t_s: float, i: int, capture_s: float, valid: bool, reason: str,
                        residual_px: float, q, cov_q, tip, cov_tip, q_prior, pixels, sigma_px,
                        frame: int, model=None) -> None:
        """`estimate` from its fields (each array as an array or its values flat, in C
        order): what a recording's writer process is sent."""
        self._put(self._write_estimate, t_s, i, capture_s, valid, reason, residual_px, q,
                  cov_q, tip, np.reshape(np.asarray(cov_tip, float), (3, 3)), q_prior,
                  pixels, sigma_px, frame, model)

    def _put(self, fn, *args) -> None:
        if self.closed:
            raise WorkerError(f"{self.path}: the recording is closed")
        fn(*args)
        self.maybe_flush()

    # -- the writer's side -----------------------------------------------------------------

    def _write_cycle(self, t_s, demand, actual, targets, true_tips) -> None:
        ns = self._ns(t_s)
        w = self._writer
        w.add_message(self._demand, ns, self._joints.encode(ns, si_joints(demand)), ns,
                      self._next())
        w.add_message(self._actual, ns, self._joints.encode(ns, si_joints(actual)), ns,
                      self._next())
        point = self._point.encode
        for i, target in enumerate(targets):
            if target is not None and all(map(math.isfinite, target)):
                w.add_message(self._target[i], ns, point(ns, _m(target)), ns, self._next())
            if true_tips is not None:
                w.add_message(self._true[i], ns, point(ns, _m(true_tips[i])), ns,
                              self._next())

    def _write_state(self, t_s, i, state, before, why) -> None:
        ns = self._ns(t_s)
        self._writer.add_message(self._state[i], ns,
                                 encode("std_msgs/msg/String", {"data": state}), ns,
                                 self._next())
        if before is not None:
            level = "error" if state == "fault" else "info"
            self._write_event(t_s, level, f"{self.names[i]}.supervisor",
                              f"{before} -> {state}" + (f": {why}" if why else ""))

    def _write_event(self, t_s, level, name, text) -> None:
        ns = self._ns(t_s)
        msg = encode("rcl_interfaces/msg/Log", {"stamp": stamp(ns), "level": _LEVEL[level],
                                                "name": name, "msg": text})
        self._writer.add_message(self._log, ns, msg, ns, self._next())

    def _write_image(self, t_s, image, annotated) -> None:
        ok, jpeg = cv2.imencode(".jpg", image, self._jpeg)
        if not ok:
            raise ValueError("JPEG encoding failed")
        self._write_jpeg(t_s, jpeg.tobytes(), annotated)

    def _write_jpeg(self, t_s, jpeg: bytes, annotated) -> None:
        ns = self._ns(t_s)
        msg = encode("sensor_msgs/msg/CompressedImage",
                     {"header": header(ns, CAMERA_FRAME), "format": "jpeg", "data": jpeg})
        channel = self._annotated if annotated else self._image
        self._writer.add_message(channel, ns, msg, ns, self._next())

    def _write_estimate(self, t_s, i, capture_s, valid, reason, residual, q, cov_q, tip,
                        cov_tip, q_prior, pixels, sigma_px, frame, model) -> None:
        ns, capture = self._ns(t_s), self._ns(capture_s)
        cov = np.zeros((6, 6))
        cov[:3, :3] = np.asarray(cov_tip, float) * 1e-6  # mm² -> m²
        cov[3:, 3:] = np.eye(3) * 1e6  # orientation: not estimated
        x, y, z = _m(np.ravel(tip))
        pose = encode("geometry_msgs/msg/PoseWithCovarianceStamped", {
            "header": header(capture, CAMERA_FRAME),
            "pose": {"pose": {"position": {"x": x, "y": y, "z": z},
                              "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
                     "covariance": cov.ravel().tolist()}})
        self._writer.add_message(self._tip[i], ns, pose, capture, self._next())
        record = {"capture_time_s": capture_s, "frame": frame, "valid": valid,
                  "reason": reason,
                  "residual_px": _num(residual), "q": _nums(q), "cov_q": _nums(cov_q),
                  "q_prior": _nums(q_prior), "pixels": _nums(pixels),
                  "sigma_px": _nums(sigma_px), "tip_mm": _nums(tip), "cov_tip": _nums(cov_tip)}
        if model:
            learnt = LearntModel.from_flat(model).as_dict()
            del learnt["frames"]
            record["model"] = learnt
        self._writer.add_message(self._estimate[i], ns, json.dumps(record).encode(), capture,
                                 self._next())

    # -- file ----------------------------------------------------------------------------
    def maybe_flush(self) -> None:
        now = time.monotonic()
        if now - self._last_flush >= self.flush_period_s:
            self._writer.flush()
            self._last_flush = now

    def close(self) -> None:
        """Write what is queued, finish the file (summary, footer) and close it."""
        if self.closed:
            return
        self.closed = True
        try:
            self._mcap.finish()
        finally:
            self._file.close()
            if self.live is not None:
                self.live.close()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _ns(self, t_s: float) -> int:
        return self.start_ns + int(round(t_s * 1e9))

    def _next(self) -> int:
        self._seq += 1
        return self._seq


def _m(p_mm) -> list[float]:
    """A point in mm, in metres."""
    return [float(v) * 1e-3 for v in p_mm]


def _num(v: float):
    v = float(v)
    return v if math.isfinite(v) else None


def _nums(a) -> list:
    # floats first: np.isfinite on each numpy scalar costs a microsecond
    return [v if math.isfinite(v) else None for v in np.asarray(a, float).ravel().tolist()]


# what the MCAP reader raises where a file ends mid-record (a record's own fields cut off
# raise struct.error from its unpacking)
_CUT = (McapError, EOFError, ValueError, OSError, struct.error)


def read_messages(path: Path, topics: set[str] | None = None):
    """(topic, log_time_ns, data bytes, schema name) of every message in file order, up to
    where a crash cut the file; the second value returned says whether it was complete."""
    out, complete = [], False
    with open(path, "rb") as f:
        reader = NonSeekingReader(f)
        try:
            for schema, channel, message in reader.iter_messages(log_time_order=False):
                if topics is None or channel.topic in topics:
                    out.append((channel.topic, message.log_time, message.data,
                                schema.name if schema else ""))
            complete = True
        except _CUT:
            pass  # cut short: what came before the cut is all there is
    return out, complete


def metadata(path: Path, name: str = "endoservo") -> dict | None:
    """A metadata record of a complete or cut-short file, by name."""
    with open(path, "rb") as f:
        reader = NonSeekingReader(f)
        try:
            for m in reader.iter_metadata():
                if m.name == name:
                    return dict(m.metadata)
        except _CUT:
            return None
    return None


def attachment(path: Path, name: str) -> bytes | None:
    """An attachment of a complete or cut-short file, by name."""
    with open(path, "rb") as f:
        reader = NonSeekingReader(f)
        try:
            for a in reader.iter_attachments():
                if a.name == name:
                    return a.data
        except _CUT:
            return None
    return None
