"""The probe's batch least squares and the recursive image-Jacobian estimators, as pure functions.

Initialisation is a batch least-squares fit over the pairs of consecutive samples
seen while the Supervisor probes (finite differences generalised: every
out-and-back joint motion gives many pairs). Afterwards one of three recursive
estimators refines J on every informative step: Broyden's rank-one secant update,
recursive least squares with exponential forgetting, or a Kalman filter on vec(J)
with random-walk process noise. Numpy only, no Drake; the JacobianEstimator
LeafSystem schedules them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from uvs.systems.immutable import Immutable

__all__ = [
    "DEFAULT_MAX_CONDITION",
    "DEFAULT_MAX_COVARIANCE",
    "DEFAULT_MIN_COVARIANCE",
    "DEFAULT_MIN_STEP",
    "ProbeSums",
    "batch_jacobian",
    "broyden_update",
    "condition_covariance",
    "kalman_update",
    "rls_update",
    "solve_probe_sums",
]

#: Largest condition number of a row's probe regressor that is still fitted.
DEFAULT_MAX_CONDITION = 1e6
#: Default step below which the pure update functions change nothing.
DEFAULT_MIN_STEP = 1e-9
#: Default eigenvalue bounds the recursive covariance is clipped to.
DEFAULT_MIN_COVARIANCE = 1e-9
DEFAULT_MAX_COVARIANCE = 1e9


def _as_pairs(
    delta_inputs: np.ndarray, delta_features: np.ndarray, row_valid: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(K, m) inputs, (K, R) features with zeros where unusable, (K, R) usable mask."""
    du = np.atleast_2d(np.asarray(delta_inputs, dtype=float))
    dy = np.atleast_2d(np.asarray(delta_features, dtype=float))
    valid = np.atleast_2d(np.asarray(row_valid, dtype=bool))
    if dy.shape != valid.shape or du.shape[0] != dy.shape[0]:
        raise ValueError(
            f"delta_inputs {du.shape}, delta_features {dy.shape} and row_valid {valid.shape} "
            "must have one row per pair (K, m), (K, R), (K, R)"
        )
    usable = valid & np.isfinite(dy) & np.all(np.isfinite(du), axis=1)[:, None]
    # Zero what is unusable so that 0 * NaN never reaches the sums.
    du = np.where(np.all(np.isfinite(du), axis=1)[:, None], du, 0.0)
    return du, np.where(usable, dy, 0.0), usable


@dataclass(frozen=True)
class ProbeSums(Immutable):
    """Per-row sufficient statistics of the probe's least-squares problem.

    For feature row r the fit is J[r] = argmin sum_k (dy[k, r] - J[r] du[k])^2
    over the pairs k where row r is valid at both ends, so each row has its own
    regressor: ``gram[r] = sum du du^T``, ``moment[r] = sum du dy[r]`` and
    ``count[r]`` pairs. Keeping sums (not the pairs) bounds the memory of a
    long probe. Instances are immutable; :meth:`add` returns a new one.

    Attributes:
        gram: (R, m, m) regressor Gram matrices.
        moment: (R, m) regressor-feature moments.
        count: (R,) number of pairs summed per row.
    """

    gram: np.ndarray
    moment: np.ndarray
    count: np.ndarray

    @classmethod
    def empty(cls, num_rows: int, num_inputs: int) -> ProbeSums:
        """Sums over no pairs, for R = ``num_rows`` features and m = ``num_inputs`` inputs."""
        return cls(
            np.zeros((num_rows, num_inputs, num_inputs)),
            np.zeros((num_rows, num_inputs)),
            np.zeros(num_rows, dtype=int),
        )

    @property
    def num_rows(self) -> int:
        return int(self.moment.shape[0])

    @property
    def num_inputs(self) -> int:
        return int(self.moment.shape[1])

    def add(self, delta_inputs: np.ndarray, delta_features: np.ndarray, row_valid: np.ndarray) -> ProbeSums:
        """These sums plus K more pairs.

        Args:
            delta_inputs: (K, m) or (m,) input differences du.
            delta_features: (K, R) or (R,) feature differences dy.
            row_valid: (K, R) or (R,) True where row r of pair k is valid at
                both ends; non-finite entries are dropped as invalid.
        """
        du, dy, usable = _as_pairs(delta_inputs, delta_features, row_valid)
        if du.shape[1] != self.num_inputs or dy.shape[1] != self.num_rows:
            raise ValueError(
                f"pairs of shape {du.shape}/{dy.shape} do not fit sums of {self.num_rows} x {self.num_inputs}"
            )
        w = usable.astype(float)
        return ProbeSums(
            self.gram + np.einsum("kr,ki,kj->rij", w, du, du),
            self.moment + np.einsum("kr,ki->ri", dy, du),
            self.count + usable.sum(axis=0),
        )


def solve_probe_sums(sums: ProbeSums, max_condition: float = DEFAULT_MAX_CONDITION) -> tuple[np.ndarray, np.ndarray]:
    """The per-row least-squares Jacobian of accumulated probe pairs.

    A row is fitted only if it has at least m pairs and its regressor is well
    conditioned (condition number of the stacked du's, i.e. sqrt of the Gram
    matrix's, at most ``max_condition``); other rows are zero and not ok.

    Args:
        sums: the accumulated pairs.
        max_condition: largest regressor condition number accepted.

    Returns:
        (J (R, m), rows_ok (R,) bool).
    """
    R, m = sums.num_rows, sums.num_inputs
    J = np.zeros((R, m))
    if R == 0:
        return J, np.zeros(0, dtype=bool)
    w, V = np.linalg.eigh(sums.gram)  # ascending eigenvalues, per row
    top = w[:, -1]
    ok = (sums.count >= m) & np.all(np.isfinite(w), axis=1) & (top > 0)
    ok &= w[:, 0] > top / float(max_condition) ** 2
    for r in np.flatnonzero(ok):
        J[r] = V[r] @ ((V[r].T @ sums.moment[r]) / w[r])
    ok &= np.all(np.isfinite(J), axis=1)
    J[~ok] = 0.0
    return J, ok


def batch_jacobian(
    delta_inputs: np.ndarray,
    delta_features: np.ndarray,
    row_valid: np.ndarray,
    *,
    min_step: float = 0.0,
    max_condition: float = DEFAULT_MAX_CONDITION,
) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares Jacobian from K pairs of input and feature differences.

    Row r of J solves dy[k, r] ~ J[r] du[k] over the pairs where that row is
    valid at both ends (a point may be lost during part of the probe), which
    generalises finite differences to any set of probe motions. A row with
    fewer than m pairs or an ill-conditioned regressor (condition number above
    ``max_condition``) is not ok and left zero.

    Args:
        delta_inputs: (K, m) input differences du (joint steps or tool twists).
        delta_features: (K, 2N) feature differences dy in px.
        row_valid: (K, 2N) bool, row r of pair k usable.
        min_step: pairs with |du| below this are dropped (no excitation).
        max_condition: see :func:`solve_probe_sums`.

    Returns:
        (J (2N, m), rows_ok (2N,) bool).
    """
    du = np.atleast_2d(np.asarray(delta_inputs, dtype=float))
    valid = np.atleast_2d(np.asarray(row_valid, dtype=bool)).copy()
    with np.errstate(invalid="ignore", over="ignore"):
        excited = np.linalg.norm(du, axis=1) >= min_step
    valid[~excited] = False
    dy = np.atleast_2d(np.asarray(delta_features, dtype=float))
    sums = ProbeSums.empty(dy.shape[1], du.shape[1]).add(du, dy, valid)
    return solve_probe_sums(sums, max_condition)


def _step(
    J: np.ndarray, d_input: np.ndarray, d_features: np.ndarray, row_valid: np.ndarray, min_step: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """Checked (J, du, dy, rows) of one recursive step, or None when it is uninformative."""
    J = np.asarray(J, dtype=float)
    du = np.asarray(d_input, dtype=float).reshape(-1)
    dy = np.asarray(d_features, dtype=float).reshape(-1)
    valid = np.asarray(row_valid, dtype=bool).reshape(-1)
    if J.shape != (dy.shape[0], du.shape[0]) or valid.shape != dy.shape:
        raise ValueError(
            f"J {J.shape} must be (len(d_features), len(d_input)) = ({dy.shape[0]}, {du.shape[0]}), "
            f"row_valid {valid.shape}"
        )
    if not np.all(np.isfinite(du)):
        return None
    norm = float(np.linalg.norm(du))
    if not (norm >= min_step and norm > 0.0 and math.isfinite(norm)):
        return None
    rows = valid & np.isfinite(dy) & np.all(np.isfinite(J), axis=1)
    if not rows.any():
        return None
    return J, du, dy, rows


def _apply_gain(
    J: np.ndarray, rows: np.ndarray, du: np.ndarray, dy: np.ndarray, k: np.ndarray, scale: float
) -> np.ndarray:
    """J with rows r replaced by J[r] + scale (dy[r] - J[r] du) k^T, where that stays finite."""
    out = J.copy()
    idx = np.flatnonzero(rows)
    with np.errstate(over="ignore", invalid="ignore"):
        innovation = dy[idx] - J[idx] @ du
        new = J[idx] + scale * np.outer(innovation, k)
    ok = np.all(np.isfinite(new), axis=1)
    out[idx[ok]] = new[ok]
    return out


def condition_covariance(
    P: np.ndarray, min_covariance: float = DEFAULT_MIN_COVARIANCE, max_covariance: float = DEFAULT_MAX_COVARIANCE
) -> np.ndarray | None:
    """P made symmetric with its eigenvalues clipped to [min, max].

    Forgetting (RLS) and process noise (Kalman) make P grow without bound in
    directions the motion does not excite (wind-up); rounding can make it lose
    definiteness. Clipping keeps the next gain finite. Returns None when P is
    not finite (the caller then keeps its previous P).
    """
    P = np.asarray(P, dtype=float)
    if not np.all(np.isfinite(P)):
        return None
    w, V = np.linalg.eigh(0.5 * (P + P.T))
    w = np.clip(w, min_covariance, max_covariance)
    out = (V * w) @ V.T
    return 0.5 * (out + out.T)


def broyden_update(
    J: np.ndarray,
    d_input: np.ndarray,
    d_features: np.ndarray,
    row_valid: np.ndarray,
    gain: float,
    *,
    min_step: float = DEFAULT_MIN_STEP,
) -> np.ndarray:
    """Broyden's rank-one secant update J + gain (dy - J du) du^T / (du^T du).

    Only the component of J along du is corrected (the secant condition
    dy = J du holds exactly after the step for gain = 1). Rows with invalid or
    non-finite features are unchanged; so is J when |du| < ``min_step`` (no
    excitation: the difference would be mostly noise) or a row would leave the
    floats.

    Args:
        J: (R, m) current estimate.
        d_input: (m,) input step du.
        d_features: (R,) feature step dy in px.
        row_valid: (R,) rows valid at both ends of the step.
        gain: step gain in (0, 1].
        min_step: smallest |du| that updates.

    Returns:
        The new (R, m) estimate (a new array).
    """
    step = _step(J, d_input, d_features, row_valid, min_step)
    if step is None:
        return np.array(J, dtype=float)
    J, du, dy, rows = step
    return _apply_gain(J, rows, du, dy, du, float(gain) / float(du @ du))


def rls_update(
    J: np.ndarray,
    P: np.ndarray,
    d_input: np.ndarray,
    d_features: np.ndarray,
    row_valid: np.ndarray,
    forgetting: float,
    *,
    min_step: float = DEFAULT_MIN_STEP,
    min_covariance: float = DEFAULT_MIN_COVARIANCE,
    max_covariance: float = DEFAULT_MAX_COVARIANCE,
) -> tuple[np.ndarray, np.ndarray]:
    """Recursive least squares with exponential forgetting.

    Every row shares the regressor du, so one (m, m) matrix P serves them all:
    k = P du / (lambda + du^T P du), J[r] += (dy[r] - J[r] du) k^T,
    P = (P - k du^T P) / lambda. Invalid rows keep their values (P still
    shrinks along du for all rows: the shared-covariance approximation).
    Nothing changes when |du| < ``min_step`` or no row is valid; P is clipped
    (:func:`condition_covariance`) against forgetting wind-up.

    Args:
        J: (R, m) current estimate.
        P: (m, m) covariance, in 1/(unit of du)^2.
        d_input: (m,) input step du.
        d_features: (R,) feature step dy in px.
        row_valid: (R,) rows valid at both ends of the step.
        forgetting: lambda in (0, 1]; past steps weigh lambda^age.
        min_step: smallest |du| that updates.
        min_covariance, max_covariance: eigenvalue bounds of P.

    Returns:
        (J, P), new arrays.
    """
    P = np.asarray(P, dtype=float)
    step = _step(J, d_input, d_features, row_valid, min_step)
    if step is None:
        return np.array(J, dtype=float), P.copy()
    J, du, dy, rows = step
    lam = float(forgetting)
    with np.errstate(over="ignore", invalid="ignore"):
        Pdu = P @ du
        denom = lam + float(du @ Pdu)
        k = Pdu / denom
        P_new = condition_covariance((P - np.outer(k, Pdu)) / lam, min_covariance, max_covariance)
    if P_new is None or not (math.isfinite(denom) and denom > 0.0) or not np.all(np.isfinite(k)):
        return J.copy(), P.copy()
    return _apply_gain(J, rows, du, dy, k, 1.0), P_new


def kalman_update(
    J: np.ndarray,
    P: np.ndarray,
    d_input: np.ndarray,
    d_features: np.ndarray,
    row_valid: np.ndarray,
    process_noise: float,
    measurement_noise: float,
    *,
    min_step: float = DEFAULT_MIN_STEP,
    min_covariance: float = DEFAULT_MIN_COVARIANCE,
    max_covariance: float = DEFAULT_MAX_COVARIANCE,
) -> tuple[np.ndarray, np.ndarray]:
    """Kalman filter step with vec(J) as the state.

    Model: vec(J) is a random walk (covariance ``process_noise`` I added per
    informative step: J changes with the motion, not with time), and the
    measurement is dy = J du + e with e ~ N(0, measurement_noise^2 I). Since
    every row has the same regressor du, the (R m, R m) covariance stays
    block diagonal with one shared (m, m) block P, and the filter is exactly
    recursive least squares without forgetting but with additive growth of P:
    P- = P + Q, k = P- du / (du^T P- du + r^2), J[r] += (dy[r] - J[r] du) k^T,
    P = P- - k du^T P-. Invalid rows keep their values; nothing changes when
    |du| < ``min_step`` or no row is valid; P is clipped
    (:func:`condition_covariance`).

    Args:
        J: (R, m) current estimate.
        P: (m, m) covariance of each row, in (px / unit of du)^2.
        d_input: (m,) input step du.
        d_features: (R,) feature step dy in px.
        row_valid: (R,) rows valid at both ends of the step.
        process_noise: variance added to P's diagonal per step.
        measurement_noise: standard deviation of dy's noise in px.
        min_step: smallest |du| that updates.
        min_covariance, max_covariance: eigenvalue bounds of P.

    Returns:
        (J, P), new arrays.
    """
    P = np.asarray(P, dtype=float)
    step = _step(J, d_input, d_features, row_valid, min_step)
    if step is None:
        return np.array(J, dtype=float), P.copy()
    J, du, dy, rows = step
    with np.errstate(over="ignore", invalid="ignore"):
        P_prior = P + float(process_noise) * np.eye(P.shape[0])
        Pdu = P_prior @ du
        innovation_var = float(du @ Pdu) + float(measurement_noise) ** 2
        k = Pdu / innovation_var
        P_new = condition_covariance(P_prior - np.outer(k, Pdu), min_covariance, max_covariance)
    if P_new is None or not (math.isfinite(innovation_var) and innovation_var > 0.0) or not np.all(np.isfinite(k)):
        return J.copy(), P.copy()
    return _apply_gain(J, rows, du, dy, k, 1.0), P_new
