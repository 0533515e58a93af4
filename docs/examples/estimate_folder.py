"""Estimate every instrument in a folder of endoscope images, with the encoders beside them.

    python docs/examples/estimate_folder.py FOLDER [CONFIG.toml]

FOLDER holds ``frames/`` (sorted PNG or JPEG) and ``encoders.csv``, as ``endoservo render``
writes them; CONFIG is the platform's (the embedded default when left out).
"""

import sys
from pathlib import Path

from drivers.sim.camera import FPS
from servo.app.images import ImagePipeline, open_frames, read_encoders
from servo.config import load_config


def main(folder: Path, config_path: str | None = None) -> None:
    config = load_config(config_path)
    names = [g.name for g in config.instruments]
    encoders = read_encoders(folder / "encoders.csv", names)
    pipeline = ImagePipeline(config, method="marker")
    _, frames = open_frames(folder, (config.camera.width_px, config.camera.height_px))
    for k, image in frames:
        if isinstance(image, str):  # an image that cannot be used: why, and on
            print(f"frame {k}: {image}")
            continue
        priors = [encoders.get((k, n)) for n in names]
        for name, e in zip(names, pipeline.step(image, priors, k / FPS), strict=True):
            x, y, z = e.p_cam_tip
            sx, sy, sz = e.tip_std_mm
            print(f"frame {k} {name}: {'valid' if e.valid else e.reason.value}, "
                  f"tip ({x:.2f}, {y:.2f}, {z:.2f}) mm +- ({sx:.2f}, {sy:.2f}, {sz:.2f})")


if __name__ == "__main__":
    main(Path(sys.argv[1]), sys.argv[2] if len(sys.argv) > 2 else None)
