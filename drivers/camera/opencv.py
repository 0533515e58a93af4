"""An OpenCV capture: a device (``device:N``), a video file, or an image folder.

OpenCV gives no trustworthy capture timestamp for most devices, so a frame's capture time
is the read's, less the configured ``latency_s`` (measure it once: film a clock). A folder
is read in sorted order, one image per read.
"""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np

from .base import MAX_PIXELS, CameraError, CameraSource, Frame, image_size

__all__ = ["OpenCvCamera"]

_SUFFIXES = (".png", ".jpg", ".jpeg")


class OpenCvCamera(CameraSource):
    def __init__(self, source: int | str, latency_s: float = 0.0) -> None:
        super().__init__()
        self.source, self.latency_s = source, latency_s
        self._files: list[Path] | None = None
        self._cap = None
        if isinstance(source, str) and Path(source).is_dir():
            self._files = sorted(p for p in Path(source).iterdir()
                                 if p.suffix.lower() in _SUFFIXES)
            if not self._files:
                raise CameraError(f"{source}: no PNG or JPEG images")
        else:
            if isinstance(source, str) and not Path(source).is_file():
                raise CameraError(f"{source}: no such file or folder")
            self._cap = cv2.VideoCapture(source)
            if not self._cap.isOpened():
                raise CameraError(f"{self.describe()}: cannot be opened")
        self._index = 0

    def describe(self) -> str:
        return f"device {self.source}" if isinstance(self.source, int) else str(self.source)

    def _read(self, timeout_s: float) -> Frame | None:
        if self._files is not None:
            if self._index >= len(self._files):
                raise CameraError(f"{self.source}: no more images")
            path = self._files[self._index]
            try:
                data = path.read_bytes()
            except OSError as exc:
                raise CameraError(f"{path}: unreadable image ({exc.strerror or exc})") from None
            size = image_size(data)
            if size is not None and not 0 < size[0] * size[1] <= MAX_PIXELS:
                raise CameraError(f"{path}: {size[0]}x{size[1]} pixels, past what is decoded")
            image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
            if image is None:
                raise CameraError(f"{path}: unreadable image")
        else:
            ok, image = self._cap.read()
            if not ok:
                raise CameraError(f"{self.describe()}: no frame (device gone or end of file)")
        frame = Frame(image, time.monotonic() - self.latency_s, self._index)
        self._index += 1
        return frame

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
        super().close()
