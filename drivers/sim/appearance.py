"""A family of endoscope looks: the project's renderer drawn as other endoscopes, tissues and
instruments look, one seed per look.

What varies, each drawn uniformly over a span a platform may show (`appearance`): the
tissue's palette (a mix of two of pink-red, pale, orange and dark red mucosa), its texture's
strength, its vessels and wet glints; the metal's albedo, its specular strength and
roughness (shininess); the light (exposure, vignetting); the sensor's noise and blur; the
stream's JPEG quality; the instrument's diameter and its distal part's length (from 2 mm
past the tip offset). The bands keep their colours: a look is not a wrong calibration.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .camera import RenderSettings

__all__ = ["PALETTES", "Look", "appearance"]

# BGR albedos of mucosa
PALETTES = ((0.36, 0.42, 0.86), (0.55, 0.58, 0.88), (0.28, 0.50, 0.86), (0.24, 0.26, 0.68))


@dataclasses.dataclass(frozen=True)
class Look:
    """A look: the renderer's settings and the instruments' (the world's and the config's
    alike: a user knows their instrument's diameter and length)."""

    seed: int
    settings: RenderSettings
    diameter_mm: float
    distal_length_mm: float

    def describe(self) -> str:
        s = self.settings
        b, g, r = s.tissue_bgr
        return (f"look {self.seed}: tissue ({b:.2f}, {g:.2f}, {r:.2f}) texture {s.texture:.1f} "
                f"vessels {s.vessels} glints {s.glints}; metal {s.metal_albedo:.2f} specular "
                f"{s.metal_specular:.1f} shininess {s.metal_shininess:.0f}; exposure "
                f"{s.exposure:.2f} vignetting {s.vignetting:.2f}; noise {s.noise_sigma:.1f} blur "
                f"{s.blur_sigma_px:.2f} px; JPEG {s.jpeg_quality}; diameter "
                f"{self.diameter_mm:.2f} mm, distal {self.distal_length_mm:.1f} mm")


def appearance(seed: int, tip_offset_mm: float, base: RenderSettings | None = None) -> Look:
    """Look ``seed`` of the family (module's note), on ``base`` (default the renderer's
    defaults); ``tip_offset_mm``: the instrument's, the distal part at least 2 mm longer."""
    base = base or RenderSettings()
    rng = np.random.default_rng((seed, 0x100C))
    a, b = rng.choice(len(PALETTES), 2, replace=False)
    w = rng.uniform()
    tissue = tuple(float(x) for x in w * np.array(PALETTES[a]) + (1 - w) * np.array(PALETTES[b]))
    settings = dataclasses.replace(
        base,
        tissue_bgr=tissue,  # type: ignore[arg-type]
        texture=float(rng.uniform(0.5, 2.0)),
        vessels=int(rng.integers(5, 41)),
        glints=int(rng.integers(0, 31)),
        metal_albedo=float(rng.uniform(0.25, 0.6)),
        metal_specular=float(rng.uniform(0.5, 1.6)),
        metal_shininess=float(rng.uniform(8.0, 60.0)),
        exposure=float(rng.uniform(0.8, 1.6)),
        vignetting=float(rng.uniform(0.3, 0.6)),
        noise_sigma=float(rng.uniform(1.0, 5.0)),
        blur_sigma_px=float(rng.uniform(0.5, 1.3)),
        jpeg_quality=int(rng.integers(60, 97)),
    )
    return Look(seed, settings, float(rng.uniform(2.8, 4.2)),
                float(tip_offset_mm + rng.uniform(2.0, 8.0)))
