"""The error distribution the detector's loss implies, and its propagation to the radar frame.

Torch-free: evaluation (`radarlabel eval`, the oracle, the rerun view) scores stored
predictions with these numbers without loading the network; detector.decode applies
`box_uncertainty` to the network's outputs.

Implied distribution. The per-value loss SL1_beta(e) / sigma + log sigma is, up to a constant,
the negative log-likelihood of the density p(e) ~ exp(-SL1_beta(e) / sigma) only when the
normaliser is ~ sigma, i.e. in the smooth-L1's linear regime (|e| >> beta), where p is a Laplace
density of scale b = sigma and variance 2 b^2. Where sigma << beta the density is Gaussian
with variance beta * sigma instead. We use the exact variance of p (closed form below, valid
for every sigma / beta) as the variance of each offset's error; `implied_variance` gives it.

Propagation to the radar frame (DESIGN.md form), with the offsets' variances V_a:
  position:  (x, y) = anchor centre + R(yaw_a) (l_a x_o, w_a y_o), linear, so exactly
             Cov = R(yaw_a) diag(l_a^2 V_xo, w_a^2 V_yo) R(yaw_a)^T -> var_x, cov_xy, var_y;
  size:      l = l_a exp(w_o): sigma_length = l sqrt(V_wo) (first order), width likewise;
  yaw:       yaw = yaw_a + atan2(sin_o, cos_o), first order:
             sigma_yaw^2 = (cos_o^2 V_sin + sin_o^2 V_cos) / (cos_o^2 + sin_o^2)^2.
The six raw sigmas (exp(s) of x_o, y_o, w_o, h_o, cos_o, sin_o) are kept beside them.

Coverage regions. The k-sigma position region is the Mahalanobis ellipse d^2 <= k^2 of the
position covariance. Under a 2D Gaussian it holds 1 - exp(-k^2 / 2): 39.35 % (k = 1) and
86.47 % (k = 2) (`GAUSSIAN_2D_SHARE`). Under the loss-implied density (independent x_o, y_o
errors in the anchor frame, each p(e) above) the share depends on sigma / beta and is
computed per prediction by `implied_position_share`: 52.38 % and 86.15 % in the Laplace
limit (sigma >> beta), the Gaussian 39.35 % and 86.47 % in the other (sigma << beta).
"""
from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
from scipy.special import erf

__all__ = ["box_uncertainty", "implied_variance", "implied_share_1d", "implied_position_share",
           "gaussian_2d_share", "GAUSSIAN_2D_SHARE", "mahalanobis2"]


def gaussian_2d_share(k: float) -> float:
    """Share of a 2D Gaussian inside its k-sigma Mahalanobis ellipse: 1 - exp(-k^2 / 2)."""
    return 1.0 - math.exp(-0.5 * k * k)


GAUSSIAN_2D_SHARE = {1: gaussian_2d_share(1.0), 2: gaussian_2d_share(2.0)}


# ----------------------------------------------------------------------------- implied density

def _parts(sigma_in: npt.ArrayLike, beta: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Pieces of p(e) ~ exp(-SL1_beta(e)/sigma): core |e| < beta is Gaussian (tau^2 = beta sigma),
    tails are exponential of scale sigma. Returns sigma, tau, Z_core, tail weight 2 sigma exp(-beta/2sigma)."""
    sigma = np.asarray(sigma_in, dtype=np.float64)
    tau = np.sqrt(beta * sigma)
    z_core = math.sqrt(2 * math.pi) * tau * erf(np.sqrt(0.5 * beta / sigma))
    z_tail = 2.0 * sigma * np.exp(-0.5 * beta / sigma)
    return sigma, tau, z_core, z_tail


def implied_variance(sigma: npt.ArrayLike, beta: float) -> np.ndarray:
    """Variance of the density ~ exp(-SL1_beta(e) / sigma): 2 sigma^2 when sigma >> beta
    (Laplace, scale sigma), beta * sigma when sigma << beta (Gaussian)."""
    sig, tau, z_core, z_tail = _parts(sigma, beta)
    m_core = tau ** 2 * z_core - 2.0 * beta * tau ** 2 * np.exp(-0.5 * beta / sig)
    m_tail = z_tail * (2 * sig ** 2 + 2 * beta * sig + beta ** 2)
    return (m_core + m_tail) / (z_core + z_tail)


def _abs_cdf(t: np.ndarray, sigma: np.ndarray, beta: float) -> np.ndarray:
    """P(|e| <= t) under the implied density (t >= 0, broadcasting)."""
    sigma, tau, z_core, z_tail = _parts(sigma, beta)
    t = np.asarray(t, dtype=np.float64)
    core = math.sqrt(2 * math.pi) * tau * erf(np.minimum(t, beta) / (math.sqrt(2.0) * tau))
    tail = z_tail * (1.0 - np.exp(-np.maximum(t - beta, 0.0) / sigma))
    return (core + tail) / (z_core + z_tail)


def _pdf(e: np.ndarray, sigma: np.ndarray, beta: float) -> np.ndarray:
    sigma, tau, z_core, z_tail = _parts(sigma, beta)
    a = np.abs(e)
    sl1 = np.where(a < beta, 0.5 * a * a / beta, a - 0.5 * beta)
    return np.exp(-sl1 / sigma) / (z_core + z_tail)


def implied_share_1d(sigma: npt.ArrayLike, beta: float, k: float) -> np.ndarray:
    """P(|e| <= k * sd) under the implied density (sd = its standard deviation).

    Gaussian limit 68.27 % / 95.45 % for k = 1 / 2; Laplace limit 75.69 % / 94.09 %.
    """
    sigma = np.asarray(sigma, dtype=np.float64)
    return _abs_cdf(k * np.sqrt(implied_variance(sigma, beta)), sigma, beta)


_NODES, _WEIGHTS = np.polynomial.legendre.leggauss(256)


def implied_position_share(sigma_xo: npt.ArrayLike, sigma_yo: npt.ArrayLike, beta: float, k: float) -> np.ndarray:
    """Expected share of truth centres inside the k-sigma Mahalanobis ellipse, per prediction,
    under independent implied densities of the x_o and y_o errors (raw sigmas, offset units).

    The ellipse is invariant to the anchor's rotation and to the l_a, w_a scaling, so only the
    raw sigmas matter. Computed by Gauss-Legendre quadrature on u = k sd_u sin(phi).
    """
    su = np.atleast_1d(np.asarray(sigma_xo, dtype=np.float64))[:, None]
    sv = np.atleast_1d(np.asarray(sigma_yo, dtype=np.float64))[:, None]
    sd_u, sd_v = np.sqrt(implied_variance(su, beta)), np.sqrt(implied_variance(sv, beta))
    # By symmetry integrate phi over [0, pi/2] (the density's cusp-like core sits at the end point).
    phi = 0.25 * math.pi * (_NODES[None, :] + 1.0)
    u = k * sd_u * np.sin(phi)
    inner = _abs_cdf(k * sd_v * np.cos(phi), sv, beta)
    integrand = _pdf(u, su, beta) * inner * k * sd_u * np.cos(phi)
    return 2.0 * (0.25 * math.pi) * (integrand * _WEIGHTS[None, :]).sum(axis=1)


def mahalanobis2(xy: npt.ArrayLike, mean_xy: npt.ArrayLike, var_x: npt.ArrayLike, cov_xy: npt.ArrayLike,
                 var_y: npt.ArrayLike) -> np.ndarray:
    """Squared Mahalanobis distance of points (N, 2) from means (N, 2) under 2x2 covariances."""
    d = np.asarray(xy, dtype=np.float64) - np.asarray(mean_xy, dtype=np.float64)
    vx, cxy, vy = (np.asarray(v, dtype=np.float64) for v in (var_x, cov_xy, var_y))
    det = vx * vy - cxy * cxy
    return (vy * d[:, 0] ** 2 - 2 * cxy * d[:, 0] * d[:, 1] + vx * d[:, 1] ** 2) / det


# ----------------------------------------------------------------------------- propagation

def box_uncertainty(offsets: npt.ArrayLike, raw_sigmas: npt.ArrayLike, anchors: npt.ArrayLike,
                    beta: float) -> np.ndarray:
    """(N, 6) var_x, cov_xy, var_y, sigma_length, sigma_width, sigma_yaw of decoded boxes.

    offsets (N, 6) and raw_sigmas (N, 6) in offset units, anchors (N, 5); before
    normalize_boxes (sigma_length belongs to the decoded l = l_a exp(w_o)).
    """
    o = np.asarray(offsets, dtype=np.float64).reshape(-1, 6)
    a = np.asarray(anchors, dtype=np.float64).reshape(-1, 5)
    var = implied_variance(np.asarray(raw_sigmas, dtype=np.float64).reshape(-1, 6), beta)
    vu, vv = a[:, 2] ** 2 * var[:, 0], a[:, 3] ** 2 * var[:, 1]
    c, s = np.cos(a[:, 4]), np.sin(a[:, 4])
    var_x = c * c * vu + s * s * vv
    var_y = s * s * vu + c * c * vv
    cov_xy = c * s * (vu - vv)
    sig_l = a[:, 2] * np.exp(o[:, 2]) * np.sqrt(var[:, 2])
    sig_w = a[:, 3] * np.exp(o[:, 3]) * np.sqrt(var[:, 3])
    co, so = o[:, 4], o[:, 5]
    r2 = np.maximum(co * co + so * so, 1e-12)
    sig_yaw = np.sqrt((co * co * var[:, 5] + so * so * var[:, 4]) / (r2 * r2))
    return np.stack([var_x, cov_xy, var_y, sig_l, sig_w, sig_yaw], axis=1)
