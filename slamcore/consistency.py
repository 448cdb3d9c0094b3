"""Filter consistency statistics: NEES and NIS with their chi-square acceptance bounds."""

import math

import numpy as np
from scipy.special import chdtri

from slamcore.angles import wrap_angle


def pose_error(estimate, truth) -> np.ndarray:
    """Estimate minus truth of a pose [x, y, theta], heading difference wrapped."""
    e = np.asarray(estimate, dtype=float)[:3] - np.asarray(truth, dtype=float)[:3]
    e[2] = wrap_angle(e[2])
    return e


def nees(error, cov) -> float:
    """Normalised estimation error squared, error^T cov^-1 error."""
    error = np.asarray(error, dtype=float)
    return float(error @ np.linalg.solve(np.asarray(cov, dtype=float), error))


def nis(innovation, S) -> float:
    """Normalised innovation squared, nu^T S^-1 nu."""
    return nees(innovation, S)


def chi2_quantile(prob: float, dof: int = 2) -> float:
    """The chi-square(dof) quantile at ``prob``: a gate that passes that share of true matches
    (closed form for 2 dof, -2 ln(1 - p), which is what every per-sighting gate uses)."""
    return -2.0 * math.log1p(-prob) if dof == 2 else float(chdtri(dof, 1.0 - prob))


def chi2_bounds(dof: int, runs: int = 1, prob: float = 0.95) -> tuple[float, float]:
    """Two-sided ``prob`` bounds of the average of ``runs`` chi-square(dof) samples."""
    tail = 0.5 * (1.0 - prob)
    # chdtri(k, q) is the chi-square(k) quantile with upper tail q (scipy.special imports fast)
    return float(chdtri(runs * dof, 1.0 - tail)) / runs, float(chdtri(runs * dof, tail)) / runs


def covariance_ellipse(mean, cov2, sigma: float = 2.0, points: int = 36) -> np.ndarray:
    """Closed outline (points+1 x 2) of the sigma-ellipse of a 2x2 covariance."""
    vals, vecs = np.linalg.eigh(np.asarray(cov2, dtype=float))
    t = np.linspace(0.0, 2.0 * math.pi, points + 1)
    circle = np.stack([np.cos(t), np.sin(t)], axis=1)
    return np.asarray(mean, dtype=float) + sigma * (circle * np.sqrt(np.maximum(vals, 0.0))) @ vecs.T
