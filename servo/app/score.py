"""``endoservo score``: tip estimates against ground truth, as a user with an optical tracker
or a rendered sequence scores them.

The truth is either the project's own ``truth.csv`` (``endoservo render``: one row per frame
and instrument, ``C_x_mm``, ``C_visible``) or the single-instrument format of other
renderers and trackers (no ``instrument`` column, ``Cx_mm``, ``C_visible`` and, when known,
``C_area_px``). The tip is marker point C. The estimates are ``endoservo estimate``'s CSV or
any CSV with at least ``frame,valid,tip_x_mm,tip_y_mm,tip_z_mm``; with
``tip_std_{x,y,z}_mm`` (and ``tip_cov_{xy,xz,yz}_mm2``, the full covariance) the reported
uncertainty is scored too (`estimator.consistency`).

Rules, per instrument: a frame of the truth without an estimate row is invalid; a valid row
with a non-finite tip is invalid; of duplicate rows for one frame the last counts; rows for
frames the truth does not have are ignored and counted. A frame has "every band visible"
when A, B and C are all visible and, where the truth gives areas, each shows at least
``--min-area-px`` pixels.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from estimator.consistency import consistency
from servo.errors import InputError

__all__ = ["WRONG_MM", "Truth", "read_estimates", "read_truth", "score", "score_files"]

WRONG_MM = 5.0  # a valid estimate further than this from the truth is "confidently wrong"
AXES = ("x", "y", "z")
BANDS = ("A", "B", "C")
SINGLE = ""  # the instrument's name in a truth file without an instrument column
_EST_NEEDED = ("frame", "valid", "tip_x_mm", "tip_y_mm", "tip_z_mm")


@dataclass(frozen=True, eq=False)
class Truth:
    frames: np.ndarray  # (n,) frame indices, sorted
    tip: np.ndarray  # (n, 3) mm, camera frame
    all_visible: np.ndarray  # (n,) bool
    has_areas: bool


def _rows(path: Path, what: str) -> tuple[list[str], list[dict[str, str]]]:
    try:
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            rows = [{(k or "").strip(): (v or "").strip() for k, v in r.items()}
                    for r in reader]
            header = [h.strip() for h in reader.fieldnames or []]
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise InputError(f"{path}: unreadable {what}: {exc}") from None
    if not header:
        raise InputError(f"{path}: empty {what}")
    return header, rows


def _num(text: str | None) -> float:
    try:
        return float(text) if text is not None else math.nan
    except ValueError:
        return math.nan


def _frame(text: str, path: Path, line: int) -> int:
    value = _num(text)
    if not math.isfinite(value) or value != int(value) or value < 0:
        raise InputError(f"{path}: line {line}: frame {text!r} is not a frame index")
    return int(value)


def read_truth(path: Path, min_area_px: float = 0.0) -> dict[str, Truth]:
    """Per instrument (``SINGLE`` when the file names none): the tip and whether every band
    shows, frame by frame."""
    header, rows = _rows(path, "truth")
    if {"Cx_mm", "Cy_mm", "Cz_mm"} <= set(header):
        tip_cols = ("Cx_mm", "Cy_mm", "Cz_mm")
    elif {"C_x_mm", "C_y_mm", "C_z_mm"} <= set(header):
        tip_cols = ("C_x_mm", "C_y_mm", "C_z_mm")
    else:
        raise InputError(f"{path}: a truth file needs the tip's columns Cx_mm,Cy_mm,Cz_mm "
                         f"(or C_x_mm,C_y_mm,C_z_mm)")
    missing = [c for c in ("frame", *(f"{b}_visible" for b in BANDS)) if c not in header]
    if missing:
        raise InputError(f"{path}: a truth file needs the columns {', '.join(missing)}")
    areas = all(f"{b}_area_px" in header for b in BANDS)
    per: dict[str, dict[int, tuple[np.ndarray, bool]]] = {}
    for line, r in enumerate(rows, start=2):
        k = _frame(r["frame"], path, line)
        tip = np.array([_num(r[c]) for c in tip_cols])
        seen = all(r[f"{b}_visible"] == "1" for b in BANDS)
        if areas:
            seen = seen and all(_num(r[f"{b}_area_px"]) >= min_area_px for b in BANDS)
        name = r.get("instrument", SINGLE)
        frames = per.setdefault(name, {})
        if k in frames:
            raise InputError(f"{path}: line {line}: frame {k} of "
                             f"{name or 'the instrument'} is there twice")
        frames[k] = (tip, seen)
    if not per:
        raise InputError(f"{path}: no truth rows")
    out = {}
    for name, frames in per.items():
        ks = np.array(sorted(frames))
        out[name] = Truth(ks, np.array([frames[k][0] for k in ks]),
                          np.array([frames[k][1] for k in ks]), areas)
    return out


@dataclass(frozen=True, eq=False)
class Estimates:
    valid: dict[int, bool]
    tip: dict[int, np.ndarray]
    cov: dict[int, np.ndarray] | None  # None when the file reports no spread


def read_estimates(path: Path) -> tuple[dict[str, Estimates], bool]:
    """Per instrument (``SINGLE`` without an instrument column): the last row of each frame;
    and whether the file has the full covariance (else the spread is per axis only)."""
    header, rows = _rows(path, "estimate file")
    missing = [c for c in _EST_NEEDED if c not in header]
    if missing:
        raise InputError(f"{path}: an estimate file needs the columns {', '.join(missing)}")
    std_cols = [f"tip_std_{a}_mm" for a in AXES]
    cov_cols = ["tip_cov_xy_mm2", "tip_cov_xz_mm2", "tip_cov_yz_mm2"]
    has_std = all(c in header for c in std_cols)
    has_cov = has_std and all(c in header for c in cov_cols)
    per: dict[str, Estimates] = {}
    for line, r in enumerate(rows, start=2):
        k = _frame(r["frame"], path, line)
        name = r.get("instrument", SINGLE)
        e = per.setdefault(name, Estimates({}, {}, {} if has_std else None))
        tip = np.array([_num(r[f"tip_{a}_mm"]) for a in AXES])
        e.valid[k] = _num(r["valid"]) == 1 and bool(np.all(np.isfinite(tip)))
        e.tip[k] = tip
        if e.cov is not None:
            std = np.array([_num(r[c]) for c in std_cols])
            P = np.diag(std ** 2)
            if has_cov:
                xy, xz, yz = (_num(r[c]) for c in cov_cols)
                P[0, 1] = P[1, 0] = xy
                P[0, 2] = P[2, 0] = xz
                P[1, 2] = P[2, 1] = yz
            e.cov[k] = P
    return per, has_cov


def _pair(truth: dict[str, Truth], estimates: dict[str, Estimates],
          instrument: str | None) -> list[tuple[str, Truth, Estimates]]:
    """Which truth goes with which estimates: by name where both name their instruments,
    else the one instrument (or ``instrument``) of the side that names several."""
    if instrument is not None:
        t = truth.get(instrument, truth.get(SINGLE))
        if t is None:
            raise InputError(f"the truth has no instrument {instrument!r} "
                             f"(it has {', '.join(sorted(truth))})")
        e = estimates.get(instrument, estimates.get(SINGLE))
        if e is None:
            raise InputError(f"the estimates have no instrument {instrument!r} "
                             f"(they have {', '.join(sorted(estimates))})")
        return [(instrument, t, e)]
    if SINGLE not in truth and SINGLE not in estimates:
        unknown = sorted(set(estimates) - set(truth))
        if unknown:
            raise InputError(f"the estimates name instruments the truth does not have: "
                             f"{', '.join(unknown)}")
        return [(n, truth[n], estimates.get(n, Estimates({}, {}, None))) for n in truth]
    if len(truth) > 1 or len(estimates) > 1:
        names = sorted(n for n in (*truth, *estimates) if n != SINGLE)
        raise InputError(f"one side names no instrument and the other has several "
                         f"({', '.join(names)}): choose one with --instrument")
    (tn, t), (en, e) = next(iter(truth.items())), next(iter(estimates.items()))
    return [(tn or en or "instrument", t, e)]


def _stats(v: np.ndarray) -> dict:
    """RMS, median, p95 and max of |v| (None where there is nothing)."""
    a = np.abs(v)
    if not a.size:
        return dict.fromkeys(("rms", "median", "p95", "max"))
    return {"rms": float(np.sqrt(np.mean(a ** 2))), "median": float(np.median(a)),
            "p95": float(np.percentile(a, 95)), "max": float(a.max())}


def score(truth: Truth, est: Estimates, wrong_mm: float = WRONG_MM) -> dict:
    """One instrument's figures (see the module's note)."""
    ks = truth.frames
    valid = np.array([est.valid.get(int(k), False) for k in ks], bool)
    tips = np.array([est.tip.get(int(k), np.full(3, np.nan)) for k in ks]).reshape(-1, 3)
    err = (tips - truth.tip)[valid]
    norm = np.linalg.norm(err, axis=1)
    vis = truth.all_visible
    out: dict = {
        "frames_truth": int(len(ks)),
        "frames_with_estimate": int(sum(int(k) in est.valid for k in ks)),
        "frames_not_in_truth": int(len(set(est.valid) - set(ks.tolist()))),
        "frames_valid": int(valid.sum()),
        "frames_every_band_visible": int(vis.sum()),
        "valid_share_every_band_visible": float(valid[vis].mean()) if vis.any() else None,
        "valid_share_elsewhere": float(valid[~vis].mean()) if (~vis).any() else None,
        "error_mm": {**{a: _stats(err[:, i]) for i, a in enumerate(AXES)},
                     "3d": _stats(norm)},
        "worst_axis_rms_mm": max((_stats(err[:, i])["rms"] for i in range(3)),
                                 default=None) if err.size else None,
        "valid_wrong_over_mm": wrong_mm,
        "frames_valid_but_wrong": int((norm > wrong_mm).sum()),
    }
    if est.cov is not None:
        covs = np.array([est.cov.get(int(k), np.full((3, 3), np.nan)) for k in ks])[valid]
        finite = np.all(np.isfinite(covs.reshape(-1, 9)), axis=1)
        c = consistency(err[finite], covs[finite])
        out["consistency"] = {"frames": int(finite.sum()), "nees_mean": c["nees_mean"],
                              "nees_median": c["nees_median"],
                              "beyond_95_percent": c["beyond_95_percent"],
                              "within_2_sigma": c["within_2_sigma"]}
    return out


def score_files(truth_path: Path, est_path: Path, min_area_px: float = 0.0,
                wrong_mm: float = WRONG_MM, instrument: str | None = None) -> dict:
    """Every instrument's figures, and how the files were read."""
    if not min_area_px >= 0 or not wrong_mm > 0:
        raise InputError("--min-area-px must be >= 0 and --wrong-mm > 0")
    truth = read_truth(truth_path, min_area_px)
    estimates, full_cov = read_estimates(est_path)
    pairs = _pair(truth, estimates, instrument)
    has_areas = all(t.has_areas for _, t, _ in pairs)
    return {"truth": str(truth_path), "estimates": str(est_path),
            "min_area_px": min_area_px if has_areas else None,
            "covariance": ("full" if full_cov else "per axis")
            if all(e.cov is not None for _, _, e in pairs) else None,
            "instruments": {name: score(t, e, wrong_mm) for name, t, e in pairs}}


def _f(v, unit: str = "", pct: bool = False) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    return f"{100 * v:.1f} %" if pct else f"{v:.3f}{unit}"


def _finite(value):
    """``value`` with every non-finite float as None (JSON has no NaN)."""
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def print_score(result: dict, out=print) -> None:
    if result["min_area_px"] is None:
        out("(the truth gives no band areas: a band counts as visible as the truth says)")
    for name, s in result["instruments"].items():
        out(f"{name}: {s['frames_valid']} of {s['frames_truth']} frames valid "
            f"({s['frames_with_estimate']} with an estimate; estimates of "
            f"{s['frames_not_in_truth']} frames the truth does not have)")
        out(f"  valid where every band is visible: "
            f"{_f(s['valid_share_every_band_visible'], pct=True)} of "
            f"{s['frames_every_band_visible']} frames; elsewhere "
            f"{_f(s['valid_share_elsewhere'], pct=True)}")
        out(f"  {'error [mm]':<12}{'rms':>8}{'median':>8}{'p95':>8}{'max':>8}")
        for axis in (*AXES, "3d"):
            st = s["error_mm"][axis]
            out(f"  {axis:<12}" + "".join(f"{_f(st[k]):>8}"
                                          for k in ("rms", "median", "p95", "max")))
        out(f"  valid but more than {s['valid_wrong_over_mm']:g} mm wrong: "
            f"{s['frames_valid_but_wrong']}")
        c = s.get("consistency")
        if c is not None:
            w = c["within_2_sigma"]
            out(f"  NEES mean {_f(c['nees_mean'])} (3 when consistent), median "
                f"{_f(c['nees_median'])}; within 2 sigma x {_f(w['x'], pct=True)} "
                f"y {_f(w['y'], pct=True)} z {_f(w['z'], pct=True)} (95 % when consistent; "
                f"{result['covariance']} covariance)")


def main_score(truth: Path, est: Path, min_area_px: float, wrong_mm: float,
               instrument: str | None, as_json: bool) -> None:
    result = score_files(truth, est, min_area_px, wrong_mm, instrument)
    if as_json:
        print(json.dumps(_finite(result), indent=1))
    else:
        print_score(result)
