"""The family of looks (`drivers.sim.appearance`)."""

import dataclasses

import numpy as np

from drivers.sim.appearance import PALETTES, appearance
from drivers.sim.camera import RenderSettings


def test_looks_are_seeded_and_within_their_spans():
    looks = [appearance(k, 6.0) for k in range(20)]
    assert appearance(3, 6.0) == looks[3]  # the same seed, the same look
    assert len({look.settings for look in looks}) == 20
    lo, hi = np.min(PALETTES, axis=0), np.max(PALETTES, axis=0)
    for look in looks:
        s = look.settings
        assert np.all(lo <= s.tissue_bgr) and np.all(np.asarray(s.tissue_bgr) <= hi)
        assert 60 <= s.jpeg_quality <= 96 and 5 <= s.vessels <= 40 and 0 <= s.glints <= 30
        assert 0.25 <= s.metal_albedo <= 0.6 and 2.8 <= look.diameter_mm <= 4.2
        assert 8.0 <= look.distal_length_mm <= 14.0  # from 2 mm past the tip offset
        assert look.describe().startswith(f"look {look.seed}:")
    # the bands keep the renderer's own settings otherwise
    base = RenderSettings()
    assert {f.name for f in dataclasses.fields(base)
            if getattr(looks[0].settings, f.name) != getattr(base, f.name)} <= {
        "tissue_bgr", "texture", "vessels", "glints", "metal_albedo", "metal_specular",
        "metal_shininess", "exposure", "vignetting", "noise_sigma", "blur_sigma_px",
        "jpeg_quality"}
