"""LQR on the linearisation and quadratic Lyapunov functions of linear closed loops."""
from __future__ import annotations

import numpy as np
import scipy.linalg

from nlc_registry import RunFailure, UsageError

__all__ = ["lqr", "lyapunov_lmi", "lyapunov_matrix", "LMIError", "NotStabilisable"]


class LMIError(RunFailure):
    """The LMI has no solution (the closed loop is not Hurwitz) or no solver could solve it."""


class NotStabilisable(UsageError):
    """LQR asked of an ``(A, B)`` that no linear feedback stabilises; the message names the mode."""


def _uncontrollable_unstable_modes(A, B, tol: float = 1e-9) -> list[complex]:
    """Eigenvalues ``lam`` of ``A`` with ``Re lam >= 0`` where ``[A - lam I, B]`` loses rank
    (the PBH test): the modes no input reaches."""
    n = A.shape[0]
    scale = max(1.0, float(np.abs(A).max()), float(np.abs(B).max()) if B.size else 0.0)
    bad = []
    for lam in np.linalg.eigvals(A):
        if lam.real < -tol * scale:
            continue
        M = np.hstack([A - lam * np.eye(n), B])
        if np.linalg.matrix_rank(M, tol=tol * scale * max(M.shape)) < n:
            bad.append(complex(lam))
    return bad


def lqr(A, B, Q=None, R=None) -> tuple[np.ndarray, np.ndarray]:
    """Continuous-time LQR: ``K = R^{-1} B^T S`` with ``S`` the stabilising ARE solution.

    Arguments:
        A: ``(n, n)``; B: ``(n, m)``; Q: ``(n, n)``, default identity; R: ``(m, m)``, default identity.

    Returns:
        ``(K, S)`` with ``u = -K x`` and ``A - B K`` Hurwitz.
    """
    A, B = np.atleast_2d(np.asarray(A, float)), np.atleast_2d(np.asarray(B, float))
    n, m = B.shape
    if A.shape != (n, n):
        raise UsageError(f"lqr: A must be ({n}, {n}) to match B of shape {B.shape}, got {A.shape}")
    Q = np.eye(n) if Q is None else np.atleast_2d(np.asarray(Q, float))
    R = np.eye(m) if R is None else np.atleast_2d(np.asarray(R, float))
    bad = _uncontrollable_unstable_modes(A, B)
    if bad:
        modes = ", ".join(f"{z.real:.4g}" + (f"{z.imag:+.4g}j" if abs(z.imag) > 1e-12 else "") for z in bad)
        raise NotStabilisable(
            f"lqr: the linearisation (A, B) at the origin cannot be stabilised: the eigenvalue(s) {modes} of A "
            "with Re >= 0 are not reached by any input (PBH test: rank [A - lam I, B] < n), so no controller "
            "makes the origin's linearisation stable, which the local certificate needs; give the system an input "
            "that acts on that mode")
    try:
        S = scipy.linalg.solve_continuous_are(A, B, Q, R)
    except (np.linalg.LinAlgError, ValueError) as e:
        raise NotStabilisable(f"lqr: the Riccati equation of (A, B) has no stabilising solution ({e}); "
                              "check that (A, B) is stabilisable and Q, R are positive definite") from None
    K = np.linalg.solve(R, B.T @ S)
    return K, S


def _require_hurwitz(A: np.ndarray, who: str) -> None:
    if not np.all(np.isfinite(A)):
        raise LMIError(f"{who}: A has entries that are not finite ({A.tolist()}); the closed loop's linearisation "
                       "is not Hurwitz")
    eig = np.linalg.eigvals(A)
    if np.max(eig.real) >= 0:
        raise LMIError(f"{who}: A is not Hurwitz (eigenvalues {eig.tolist()}); no quadratic Lyapunov function exists")


def lyapunov_matrix(A, Q=None) -> np.ndarray:
    """``P`` with ``A^T P + P A = -Q`` (``Q`` the identity by default), symmetrised: the
    minimiser of :func:`lyapunov_lmi`'s problem in closed form
    (``scipy.linalg.solve_continuous_lyapunov``, a Bartels-Stewart solve). It is what the local
    certificate and the pre-training use: the same matrix to the LMI solver's tolerance, in
    microseconds and without importing cvxpy (0.8 s a process). The certificate does not trust
    it: ``nlc.certificate`` bounds ``lambda_min(P)`` and ``lambda_min(-(A^T P + P A))`` itself.
    """
    A = np.atleast_2d(np.asarray(A, float))
    n = A.shape[0]
    Q = np.eye(n) if Q is None else np.atleast_2d(np.asarray(Q, float))
    _require_hurwitz(A, "lyapunov_matrix")
    P = scipy.linalg.solve_continuous_lyapunov(A.T, -Q)
    P = 0.5 * (P + P.T)
    if not (np.all(np.isfinite(P)) and np.linalg.eigvalsh(P).min() > 0):
        raise LMIError("lyapunov_matrix: the Lyapunov equation's solution is not positive definite in floating "
                       "point (A is too close to having an eigenvalue on the imaginary axis)")
    return P


def lyapunov_lmi(A, Q=None, eps: float = 1e-8) -> np.ndarray:
    """``P`` minimising ``trace(P)`` subject to ``A^T P + P A + Q <= 0``, ``P >= eps I`` (cvxpy).

    For Hurwitz ``A`` the minimiser is the solution of ``A^T P + P A = -Q``
    (``scipy.linalg.solve_continuous_lyapunov``); the LMI form is what extends to robust and
    local-certificate variants. Solved with CLARABEL, falling back to SCS.
    """
    import cvxpy as cp

    A = np.atleast_2d(np.asarray(A, float))
    n = A.shape[0]
    Q = np.eye(n) if Q is None else np.atleast_2d(np.asarray(Q, float))
    _require_hurwitz(A, "lyapunov_lmi")
    P = cp.Variable((n, n), symmetric=True)
    M = A.T @ P + P @ A + Q
    problem = cp.Problem(cp.Minimize(cp.trace(P)), [0.5 * (M + M.T) << 0, P >> eps * np.eye(n)])
    errors = []
    for solver in ("CLARABEL", "SCS"):
        if solver not in cp.installed_solvers():
            continue
        try:
            problem.solve(solver=solver)
        except cp.error.SolverError as e:
            errors.append(f"{solver}: {e}")
            continue
        if problem.status in ("optimal", "optimal_inaccurate") and P.value is not None:
            value = 0.5 * (P.value + P.value.T)
            return value
        errors.append(f"{solver}: status {problem.status}")
    raise LMIError("lyapunov_lmi: no solver found a solution (" + "; ".join(errors) + ")")
