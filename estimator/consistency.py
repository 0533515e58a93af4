"""Whether an estimator's reported uncertainty is its error's: the normalised estimation
error squared (NEES) and the share of errors within two reported standard deviations.

For a Gaussian error ``e`` (3,) whose covariance is the reported ``P`` (3, 3),
``e^T P^-1 e`` is chi-square with 3 degrees of freedom: mean 3, median 2.37, above 7.815 one
time in twenty (Bar-Shalom, Li and Kirubarajan, *Estimation with Applications to Tracking and
Navigation*, 2001, sec. 5.4). On each axis ``|e_i| <= 2 sqrt(P_ii)`` holds 95.4 % of the time.
An estimator whose NEES runs above those, or whose errors fall outside 2 sigma more often,
claims more than it delivers, however small its errors.
"""

from __future__ import annotations

import numpy as np

__all__ = ["CHI2_3_95", "CHI2_3_99", "CHI2_4_99", "WITHIN_2_SIGMA", "consistency",
           "normalised_error"]

CHI2_3_95 = 7.815  # chi-square, 3 degrees of freedom, 95 %
CHI2_3_99 = 11.345  # and 99 %
CHI2_4_99 = 13.277  # 4 degrees of freedom, 99 %
WITHIN_2_SIGMA = 0.954  # a Gaussian's share within two standard deviations
AXES = ("x", "y", "z")


def normalised_error(err: np.ndarray, cov: np.ndarray) -> float:
    """``err^T cov^-1 err`` of one estimate (inf for a singular ``cov``)."""
    try:
        return float(err @ np.linalg.solve(cov, err))
    except np.linalg.LinAlgError:
        return float("inf")


def consistency(errors: np.ndarray, covs: np.ndarray) -> dict:
    """Over estimates with errors (n, 3) and their reported covariances (n, 3, 3): the NEES
    mean (3 when consistent) and median (2.37), the share above the chi-square 95 % bound
    (5 %), the RMS error over the RMS reported spread ``sqrt(trace P)`` (1), and per axis the
    share within two reported sigma (0.954). NaN where there is no estimate."""
    errors = np.asarray(errors, float).reshape(-1, 3)
    covs = np.asarray(covs, float).reshape(-1, 3, 3)
    if not len(errors):
        nan = float("nan")
        return {"nees_mean": nan, "nees_median": nan, "beyond_95_percent": nan,
                "error_over_spread": nan, "within_2_sigma": dict.fromkeys(AXES, nan)}
    nees = np.array([normalised_error(e, P) for e, P in zip(errors, covs, strict=True)])
    sigma = np.sqrt(np.clip(np.diagonal(covs, axis1=1, axis2=2), 0.0, None))
    within = np.mean(np.abs(errors) <= 2.0 * sigma, axis=0)
    spread = np.trace(covs, axis1=1, axis2=2)
    return {"nees_mean": float(np.mean(nees)), "nees_median": float(np.median(nees)),
            "beyond_95_percent": float(np.mean(nees > CHI2_3_95)),
            "error_over_spread": float(np.sqrt(np.mean(np.sum(errors ** 2, axis=1))
                                               / np.mean(spread))),
            "within_2_sigma": dict(zip(AXES, within.tolist(), strict=True))}
