"""Ring markers on the instrument at A, B, C: what the renderer paints and the detector seeks.

Plain data, shared by both sides so that the estimator receives only what a user configures
(colours, band width), never what the renderer knows beyond that.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["PALETTE", "MarkerSet", "MarkerSpec", "default_markers"]


@dataclass(frozen=True)
class MarkerSpec:
    """One marker colour: ``color_bgr`` the band's albedo (0-255, painting), and its HSV
    range for segmentation (OpenCV scale: H 0-179, S and V 0-255; ``hsv_low`` > ``hsv_high``
    in H wraps through red)."""

    name: str
    color_bgr: tuple[int, int, int]
    hsv_low: tuple[int, int, int]
    hsv_high: tuple[int, int, int]


@dataclass(frozen=True)
class MarkerSet:
    """The bands at A, B, C (in that order), ``width_mm`` along the instrument."""

    width_mm: float
    markers: tuple[MarkerSpec, MarkerSpec, MarkerSpec]
    min_area_px: int = 6


PALETTE = {
    "green": MarkerSpec("green", (30, 230, 20), (45, 70, 30), (85, 255, 255)),
    "blue": MarkerSpec("blue", (240, 70, 10), (98, 60, 30), (128, 255, 255)),
    "yellow": MarkerSpec("yellow", (0, 215, 255), (19, 90, 35), (36, 255, 255)),
}


def default_markers(shift: int = 0) -> MarkerSet:
    """Green, blue and yellow at A, B, C (hues far from tissue, red to pink, and from metal,
    none), cyclically shifted by ``shift`` for a second instrument: where two instruments
    cross, the bands that meet (A with A, B with B) then differ in colour."""
    names = ("green", "blue", "yellow")
    order = [names[(k + shift) % 3] for k in range(3)]
    a, b, c = (PALETTE[n] for n in order)
    return MarkerSet(width_mm=2.0, markers=(a, b, c))
