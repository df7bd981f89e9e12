"""Generic Kalman-filter primitives (numpy only, no Drake).

Thesis references (Chapter 4):

* KF prediction (4.5)-(4.7), correction (4.8)/(4.13), covariance update (4.14);
* EKF prediction/correction (4.19)-(4.21), Fig. 4.4 / Algorithm 1;
* Unscented transform (4.29)/(4.30) and UKF (4.31)-(4.39), with the kappa-weighted
  2n+1 sigma points (4.42)/(4.43): ``W0 = kappa/(n+kappa)``, ``Wi = 1/(2(n+kappa))``;
* augmented UKF (4.40)/(4.41), the form used by Algorithm 2.

Every update symmetrises P. Gains are obtained with ``np.linalg.solve`` (never ``inv``):
because P and S are symmetric, ``K = P H^T S^-1`` equals ``solve(S, H P)^T``.

Conventions: sigma points are returned as the rows of a ``(2n+1, n)`` array (FilterPy's
layout); the offsets are the columns of the lower Cholesky factor ``L`` of ``(n+kappa) P``
(the reconstructed reading of (4.29), spec ch4_5 §1.8).
"""
from __future__ import annotations

import math
from typing import Callable, Optional, Tuple

import numpy as np

__all__ = [
    "valid_measurement",
    "symmetrize",
    "kf_predict",
    "ekf_predict",
    "kf_update",
    "pose_only_update",
    "sigma_weights",
    "sigma_points",
    "unscented_transform",
    "ukf_predict",
    "ukf_update",
    "ukf_step",
    "ukf_augmented_predict",
    "ukf_augmented_update",
    "ukf_augmented_step",
]


def valid_measurement(z, expected_len: int) -> bool:
    """True iff ``z`` is a 1-D vector of ``expected_len`` finite numbers.

    Used by every kernel before a correction: an invalid measurement (None, wrong size,
    NaN or +-inf anywhere) makes the kernel skip the correction (predict only) so that
    x and P are never corrupted. Cheap: one conversion plus a finite-sum test.
    """
    if z is None:
        return False
    try:
        za = np.asarray(z, dtype=float)
    except (TypeError, ValueError):
        return False
    if za.ndim != 1 or za.shape[0] != expected_len:
        return False
    # sum of floats is finite iff every entry is finite (barring overflow of huge
    # finite values, which are rejected as well - they are not sensor readings).
    return math.isfinite(float(za.sum())) if expected_len else True


def symmetrize(P: np.ndarray) -> np.ndarray:
    """Return ``(P + P^T)/2``."""
    return 0.5 * (P + P.T)


def kf_predict(x, P, A, B, u, Q) -> Tuple[np.ndarray, np.ndarray]:
    """KF time update (4.7): ``x = A x + B u``, ``P = A P A^T + Q``.

    ``B``/``u`` may be None (no input)."""
    xn = A @ x
    if B is not None and u is not None:
        xn = xn + B @ u
    Pn = A @ P @ A.T + Q
    return xn, 0.5 * (Pn + Pn.T)


def ekf_predict(x, P, f_x, F, Q) -> Tuple[np.ndarray, np.ndarray]:
    """EKF time update (Fig. 4.4 / Alg. 1 PREDICT) with ``f_x = f(x_{k-1}, u_{k-1}, 0)``
    already evaluated and ``F`` the Jacobian (4.21) at ``(x_{k-1}, u_{k-1})``; ``W = I``.

    ``x`` is unused (kept for signature symmetry with kf_predict)."""
    Pn = F @ P @ F.T + Q
    return np.asarray(f_x, dtype=float), 0.5 * (Pn + Pn.T)


def kf_update(x, P, z, H, R, hx=None, solve=np.linalg.solve):
    """KF/EKF correction (4.8), (4.13), (4.14).

    ``nu = z - H x`` (or ``z - hx`` when the predicted measurement ``hx = h(x)`` is given,
    EKF form), ``S = H P H^T + R``, ``K = P H^T S^-1`` (via solve), ``x += K nu``,
    ``P = P - K H P`` symmetrised.

    ``solve(A, B)`` solves ``A X = B``; :mod:`evloc_drake.codegen` passes a symbolic one (and object
    arrays of symbols) to trace this same correction into C.

    Returns ``(x, P, nu, S)``.
    """
    HP = H @ P
    S = HP @ H.T + R
    S = 0.5 * (S + S.T)
    nu = z - (H @ x if hx is None else hx)
    Kt = solve(S, HP)  # = K^T  (P, S symmetric)
    xn = x + Kt.T @ nu
    Pn = P - Kt.T @ HP
    return xn, 0.5 * (Pn + Pn.T), nu, S


def pose_only_update(x, P, z, R, update_cross: bool, solve=np.linalg.solve):
    """Pose-block correction with H_p = I_3 (Alg 6/7/8 global stage, (5.33)-(5.35), (5.43)/(5.45)):
    ``K_p = P_p (P_p + R)^-1`` (via solve), ``x_p += K_p (z - x_p)``, ``P_p -= K_p P_p``; the velocity
    states and P_v are untouched. ``update_cross``: also ``P_pv <- (I - K_p) P_pv`` (the Joseph form of
    the pose-only gain, see ``filters.CascadeReducedEKF``); else the cross blocks are copied.

    ``solve`` as in :func:`kf_update` (object arrays of symbols keep their dtype).
    """
    dtype = object if np.asarray(P).dtype == object else float
    Pp = P[:3, :3]
    S = Pp + R
    Kt = solve(0.5 * (S + S.T), Pp)       # K_p^T
    xn = np.array(x, dtype=dtype)
    xn[:3] = x[:3] + Kt.T @ (z - x[:3])
    Pn = np.array(P, dtype=dtype)
    Ppn = Pp - Kt.T @ Pp
    Pn[:3, :3] = 0.5 * (Ppn + Ppn.T)
    if update_cross and P.shape[0] > 3:
        C = P[:3, 3:] - Kt.T @ P[:3, 3:]           # (I - K_p) P_pv
        Pn[:3, 3:] = C
        Pn[3:, :3] = C.T
    return xn, Pn


# ----------------------------------------------------------------------------- UKF


def sigma_weights(n: int, kappa: float) -> np.ndarray:
    """Weights (4.43): ``W0 = kappa/(n+kappa)``, ``Wi = 1/(2(n+kappa))``, i = 1..2n."""
    if n + kappa == 0:
        raise ValueError("n + kappa must be non-zero")
    W = np.full(2 * n + 1, 0.5 / (n + kappa))
    W[0] = kappa / (n + kappa)
    return W


def sigma_points(x, P, kappa: float):
    """Sigma points (4.42): ``X0 = x``, ``X_i = x + L_i``, ``X_{n+i} = x - L_i`` with
    ``L`` the lower Cholesky factor of ``(n+kappa) P`` and ``L_i`` its i-th column.

    Returns ``(X, W)``: ``X`` of shape ``(2n+1, n)`` (one point per row), ``W`` (4.43).
    """
    x = np.asarray(x, dtype=float)
    n = x.shape[0]
    L = np.linalg.cholesky((n + kappa) * P)
    X = np.empty((2 * n + 1, n))
    X[0] = x
    X[1 : n + 1] = x + L.T
    X[n + 1 :] = x - L.T
    return X, sigma_weights(n, kappa)


def unscented_transform(Y: np.ndarray, W: np.ndarray, noise=None):
    """(4.30)/(4.33): weighted mean and covariance of the transformed points (rows of Y),
    plus the additive noise covariance when given."""
    m = W @ Y
    D = Y - m
    C = (D.T * W) @ D
    if noise is not None:
        C = C + noise
    return m, 0.5 * (C + C.T)


def _apply(fn, X, vectorized):
    if vectorized:
        return np.asarray(fn(X.T), dtype=float).T
    return np.array([fn(s) for s in X], dtype=float)


def ukf_predict(x, P, fx: Callable, Q, kappa: float, vectorized: bool = False):
    """UKF time update (4.31)-(4.33) with kappa weights (4.42)/(4.43), additive Q.

    ``fx(x) -> x_next`` (input already bound). With ``vectorized=True``, ``fx`` gets an
    ``(n, 2n+1)`` array of points as columns and must return the same layout.
    Returns ``(x_pred, P_pred, X_f)`` where ``X_f`` are the propagated points (rows).
    """
    X, W = sigma_points(x, P, kappa)
    Xf = _apply(fx, X, vectorized)
    xm, Pm = unscented_transform(Xf, W, Q)
    return xm, Pm, Xf


def ukf_update(x, P, hx: Callable, z, R, kappa: float, sigmas=None, vectorized: bool = False):
    """UKF measurement update (4.34)-(4.39).

    By default the sigma points are re-drawn from ``(x, P)`` (4.34); pass ``sigmas`` (the
    propagated points of the prediction) for the cheaper re-use variant (UKF_REUSE,
    FilterPy's behaviour). Returns ``(x, P, nu, S)`` with ``S = P_z``.
    """
    n = x.shape[0]
    if sigmas is None:
        X, W = sigma_points(x, P, kappa)
    else:
        X, W = sigmas, sigma_weights(n, kappa)
    Z = _apply(hx, X, vectorized)
    zm, S = unscented_transform(Z, W, R)
    Pxz = ((X - x).T * W) @ (Z - zm)
    Kt = np.linalg.solve(S, Pxz.T)  # K^T
    nu = z - zm
    xn = x + Kt.T @ nu
    Pn = P - Kt.T @ S @ Kt
    return xn, 0.5 * (Pn + Pn.T), nu, S


def ukf_step(x, P, fx, hx, z, Q, R, kappa: float, redraw: bool = True, vectorized: bool = False):
    """One additive-noise UKF step (4.31)-(4.39) with the thesis's kappa weights.

    ``redraw=True`` re-draws the sigma points after the prediction (4.34); ``False``
    re-uses the propagated ones (UKF_REUSE, as FilterPy does). If ``z`` is None, only the
    prediction is done. Returns ``(x, P, nu, S)`` (``nu``, ``S`` None without update).
    """
    xm, Pm, Xf = ukf_predict(x, P, fx, Q, kappa, vectorized)
    if z is None:
        return xm, Pm, None, None
    return ukf_update(xm, Pm, hx, z, R, kappa, None if redraw else Xf, vectorized)


def _aug_points(x, P, blocks, kappa):
    n = x.shape[0]
    dims = [b.shape[0] for b in blocks]
    na = n + sum(dims)
    xa = np.zeros(na)
    xa[:n] = x
    Pa = np.zeros((na, na))
    Pa[:n, :n] = P
    i = n
    for b, d in zip(blocks, dims):
        Pa[i : i + d, i : i + d] = b
        i += d
    return sigma_points(xa, Pa, kappa)


def ukf_augmented_predict(x, P, f: Callable, Q, kappa: float, vectorized: bool = False):
    """Augmented UKF prediction (4.40)/(4.41): state ``[x, w]``, ``P^a = blkdiag(P, Q)``,
    ``f(x, w)`` receives the noise part of each sigma point; no ``+Q`` in (4.33).

    ``kappa`` applies to the augmented dimension. Returns ``(x_pred, P_pred)``.
    """
    n = x.shape[0]
    Xa, W = _aug_points(x, P, [Q], kappa)
    if vectorized:
        Xf = np.asarray(f(Xa[:, :n].T, Xa[:, n:].T), dtype=float).T
    else:
        Xf = np.array([f(s[:n], s[n:]) for s in Xa], dtype=float)
    return unscented_transform(Xf, W)


def ukf_augmented_update(x, P, h: Callable, z, R, kappa: float, vectorized: bool = False):
    """Augmented UKF correction: sigma points of ``[x, n]`` with ``blkdiag(P, R)``,
    ``h(x, n)`` gets the noise part, no ``+R`` in (4.36). Returns ``(x, P, nu, S)``."""
    n = x.shape[0]
    Xa, W = _aug_points(x, P, [R], kappa)
    X = Xa[:, :n]
    if vectorized:
        Z = np.asarray(h(X.T, Xa[:, n:].T), dtype=float).T
    else:
        Z = np.array([h(s[:n], s[n:]) for s in Xa], dtype=float)
    zm, S = unscented_transform(Z, W)
    xm = W @ X
    Pxz = ((X - xm).T * W) @ (Z - zm)
    Kt = np.linalg.solve(S, Pxz.T)
    nu = z - zm
    xn = x + Kt.T @ nu
    Pn = P - Kt.T @ S @ Kt
    return xn, 0.5 * (Pn + Pn.T), nu, S


def ukf_augmented_step(x, P, f: Callable, h: Callable, z, Q, R, kappa: float,
                       redraw: bool = True, vectorized: bool = False):
    """Algorithm 2 (augmented UKF, spec ch4_5 §2.5) for one step.

    Augmented state ``x^a = [x, w, n]``, ``P^a = blkdiag(P, Q, R)`` (4.40)/(4.41), dimension
    ``na = n + n_w + n_z``, kappa weights of dimension ``na``. Prediction through
    ``f(x, w)`` with no ``+Q``; the points are then re-drawn from
    ``blkdiag(P_pred, Q, R)`` (``redraw=True``, "Obtener puntos sigma", reconstructed) or
    the propagated points with their original noise parts are re-used
    (``redraw=False``, the classic augmented UKF); ``h(x, n)`` without ``+R``.
    ``z=None`` means prediction only. Returns ``(x, P, nu, S)``.
    """
    n = x.shape[0]
    nw = Q.shape[0]
    Xa, W = _aug_points(x, P, [Q, R], kappa)
    Xx, Xw, Xn = Xa[:, :n], Xa[:, n : n + nw], Xa[:, n + nw :]
    if vectorized:
        Xf = np.asarray(f(Xx.T, Xw.T), dtype=float).T
    else:
        Xf = np.array([f(a, b) for a, b in zip(Xx, Xw)], dtype=float)
    xm, Pm = unscented_transform(Xf, W)
    if z is None:
        return xm, Pm, None, None
    if redraw:
        Xa2, _ = _aug_points(xm, Pm, [Q, R], kappa)
        X2, Xn2 = Xa2[:, :n], Xa2[:, n + nw :]
    else:
        X2, Xn2 = Xf, Xn
    if vectorized:
        Z = np.asarray(h(X2.T, Xn2.T), dtype=float).T
    else:
        Z = np.array([h(a, b) for a, b in zip(X2, Xn2)], dtype=float)
    zm, S = unscented_transform(Z, W)
    Pxz = ((X2 - xm).T * W) @ (Z - zm)
    Kt = np.linalg.solve(S, Pxz.T)
    nu = z - zm
    xn = xm + Kt.T @ nu
    Pn = Pm - Kt.T @ S @ Kt
    return xn, 0.5 * (Pn + Pn.T), nu, S
