"""Standard errors and identifiability of a fit, from its Jacobian at the optimum.

The equations are those of :mod:`jaxhydro.estimation` (Uncertainty): sandwich covariance
``F^-1 M F^-1`` with per-channel residual variances and autocorrelation factors, and the
eigen-decomposition of the data-only information of the physical parameters.
"""

from __future__ import annotations

import math

import numpy as np

CHANNELS = ("y", "p1", "p2")


def sandwich_covariance(
    r_data: np.ndarray,
    j_data: np.ndarray,
    mask: np.ndarray,
    p: int,
    prior_sigma: float | None,
    max_lag: int,
) -> tuple[np.ndarray, np.ndarray, float, dict, dict]:
    """Covariance of the fitted coordinates ``z`` at the optimum, segment states marginalised.

    ``r_data`` [3 S (L+1)]: the weighted data residuals (channels y, p1, p2, masked);
    ``j_data`` [3 S (L+1), p + 4 S]: their Jacobian, the ``p`` physical coordinates first;
    ``mask`` [S, L+1]: 1 for real samples. Returns ``(cov_z, schur, s2, per, kappa)``:
    ``cov_z`` [p, p] the sandwich covariance ``(F^-1 M F^-1)[:p, :p]`` with ``F = J^T J +
    prior`` and ``M = prior + sum_c s_c^2 kappa_c J_c^T J_c``; ``schur`` [p, p] the data-only
    information of ``z`` with the segment states marginalised (Schur complement); ``s2`` the
    overall residual variance ``r^T r / (N - P)``; ``per`` and ``kappa`` per channel the
    residual variance ``s_c^2`` and the autocorrelation factor ``kappa_c``.
    """
    n_nuis = j_data.shape[1] - p
    n_samples = int(mask.ravel().sum())
    n_data = 3 * n_samples
    dof = max(n_data - p - n_nuis, 1)
    s2 = float(np.sum(r_data**2) / dof)
    r3 = r_data.reshape(3, -1)
    per = {
        ch: float(np.sum(r3[i] ** 2) / max(n_samples - (p + n_nuis) / 3, 1))
        for i, ch in enumerate(CHANNELS)
    }
    # Information in the fitted coordinates; nuisance states marginalised (Schur complement).
    jz, ja = j_data[:, :p], j_data[:, p:]
    f_zz, f_za, f_aa = jz.T @ jz, jz.T @ ja, ja.T @ ja
    schur = f_zz - f_za @ _pinv_sym(f_aa) @ f_za.T
    prior_info = np.eye(p) / prior_sigma**2 if prior_sigma is not None else np.zeros((p, p))
    # Sandwich covariance F^-1 M F^-1 with a per-channel meat s_c^2 kappa_c J_c^T J_c: s_c^2
    # the channel's residual variance, kappa_c >= 1 the long-run variance factor of its
    # residuals' autocorrelation (Bartlett window). White residuals give
    # kappa = 1, s^2 = 1 and the plain inverse information.
    kappa = _autocorrelation_factor(r_data.reshape((3,) + mask.shape), mask, max_lag)
    f_full = j_data.T @ j_data
    f_full[:p, :p] += prior_info
    meat = np.zeros_like(f_full)
    meat[:p, :p] += prior_info
    jc = j_data.reshape(3, -1, j_data.shape[1])
    for i, ch in enumerate(CHANNELS):
        meat += per[ch] * kappa[ch] * (jc[i].T @ jc[i])
    f_inv = _pinv_sym(f_full)
    cov_z = (f_inv @ meat @ f_inv)[:p, :p]
    return cov_z, schur, s2, per, kappa


def identifiability(
    info: np.ndarray, scale: np.ndarray, names: tuple[str, ...], max_relative_se: float
) -> tuple[float, list, set]:
    """Condition number and near-null directions of the data information ``info`` [p, p].

    ``info``: data-only information of the fitted coordinates divided by ``s^2``; ``scale``
    [p]: relative change of each parameter per unit of its coordinate, so that ``info /
    (scale scale^T)`` is the information per unit relative change. Returns ``(cond,
    near_null, flagged)``: the condition number (``inf`` when singular), the directions whose
    standard error exceeds ``max_relative_se`` as ``(standard error, {name: component})``
    (components of magnitude >= 0.2), and the names with a component >= 0.5 in one of them.
    """
    p = len(names)
    flagged = set()
    info_rel = info / np.outer(scale, scale)
    w, vecs = np.linalg.eigh(0.5 * (info_rel + info_rel.T))
    w = np.maximum(w, 0.0)
    cond = float(w.max() / w.min()) if w.min() > 0 else math.inf
    near_null = []
    for k in range(p):
        sd_dir = 1.0 / math.sqrt(w[k]) if w[k] > 0 else math.inf
        if sd_dir > max_relative_se:
            order = np.argsort(-np.abs(vecs[:, k]))
            comps = {names[i]: float(vecs[i, k]) for i in order if abs(vecs[i, k]) >= 0.2}
            near_null.append((sd_dir, comps))
            for nm, comp in comps.items():
                if abs(comp) >= 0.5:
                    flagged.add(nm)
    return cond, near_null, flagged


def _autocorrelation_factor(r: np.ndarray, mask: np.ndarray, max_lag: int) -> dict:
    """Per channel, ``kappa = max(1, 1 + 2 sum_k (1 - k/(K+1)) rho_k)`` over lags 1..K.

    ``r``: [3, S, L+1] residuals, ``mask`` [S, L+1]; autocorrelations ``rho_k`` within
    segments. ``kappa`` is the factor by which correlated residuals inflate the variance of
    a mean (Bartlett/Newey-West window); floored at 1 (conservative).
    """
    out = {}
    for i, ch in enumerate(CHANNELS):
        x = r[i] * mask
        denom = float(np.sum(x * x))
        kappa = 1.0
        if denom > 0 and max_lag > 0:
            for k in range(1, min(max_lag, x.shape[1] - 1) + 1):
                rho = float(np.sum(x[:, k:] * x[:, :-k])) / denom
                kappa += 2 * (1 - k / (max_lag + 1)) * rho
        out[ch] = max(1.0, kappa)
    return out


def _pinv_sym(m: np.ndarray) -> np.ndarray:
    """Pseudo-inverse of a symmetric positive semi-definite matrix (Jacobi-scaled eigh)."""
    if m.size == 0:
        return m
    d = np.sqrt(np.maximum(np.diag(m), 1e-300))
    ms = m / np.outer(d, d)
    w, v = np.linalg.eigh(0.5 * (ms + ms.T))
    keep = w > max(w.max(), 0.0) * 1e-13
    inv = (v[:, keep] / w[keep]) @ v[:, keep].T
    return inv / np.outer(d, d)
