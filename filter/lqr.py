"""LQR design: zero-order-hold discretization, continuous and discrete LQR, PBH checks.

Names and shapes follow python-control / MATLAB: ``lqr(A, B, Q, R)`` and ``dlqr(A, B, Q, R)``
return ``(K, P, eigenvalues)`` where ``K`` is (m, n), ``P`` (n, n) solves the Riccati equation and
``eigenvalues`` are those of the closed loop ``A - B K``. The law is ``u = -K x`` in deviation
coordinates.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg as la

__all__ = [
    "check_stabilizable_detectable",
    "check_weight",
    "controllability_rank",
    "discretize",
    "dlqr",
    "lqr",
    "pbh_uncontrollable_modes",
    "spectral_radius",
]

_TOL = 1e-9


def _as_matrix(name: str, M: np.ndarray, shape: tuple[int, int] | None = None) -> np.ndarray:
    M = np.atleast_2d(np.asarray(M, dtype=float))
    if M.ndim != 2:
        raise ValueError(f"{name} must be a matrix, got an array of {M.ndim} dimensions")
    if shape is not None and M.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {M.shape}")
    if not np.all(np.isfinite(M)):
        raise ValueError(f"{name} has non-finite entries")
    return M


def _check_design(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, ...]:
    A = _as_matrix("A", A)
    n = A.shape[0]
    if A.shape != (n, n):
        raise ValueError(f"A must be square, got {A.shape}")
    B = _as_matrix("B", B)
    if B.shape[0] != n:
        B = B.T if B.shape[1] == n else B
    B = _as_matrix("B", B, (n, B.shape[1]))
    m = B.shape[1]
    Q = check_weight("Q", _as_matrix("Q", Q, (n, n)), definite=False)
    R = check_weight("R", _as_matrix("R", R, (m, m)), definite=True)
    return A, B, Q, R


def check_weight(name: str, W: np.ndarray, *, definite: bool) -> np.ndarray:
    """``W`` symmetrized, after checking that it is symmetric and positive (semi-)definite.

    Parameters
    ----------
    name : str
        The weight's name in messages (``Q``, ``R``, ``weight``).
    W : ndarray, shape (k, k)
        The weight matrix, finite.
    definite : bool
        Require positive definite (``R``, a QP metric) rather than semi-definite (``Q``).

    Raises
    ------
    ValueError
        Naming the weight and its smallest eigenvalue, or its asymmetry.
    """
    if not np.allclose(W, W.T, atol=1e-12, rtol=1e-9):
        raise ValueError(f"{name} must be symmetric (largest |W - Wᵀ| = {np.abs(W - W.T).max():.3g})")
    W = (W + W.T) / 2
    smallest = float(np.min(la.eigvalsh(W)))
    if definite and smallest <= 1e-12 * max(1.0, float(np.abs(W).max())):
        raise ValueError(f"{name} must be positive definite (smallest eigenvalue {smallest:.3g})")
    if not definite and smallest < -1e-10 * max(1.0, float(np.abs(W).max())):
        raise ValueError(f"{name} must be positive semi-definite (smallest eigenvalue {smallest:.3g})")
    return W


def pbh_uncontrollable_modes(A: np.ndarray, B: np.ndarray, *, discrete: bool) -> list[complex]:
    """Eigenvalues of ``A`` that fail the PBH test ``rank [A - λI, B] = n`` and are not stable.

    Stable means ``Re λ < 0`` (continuous) or ``|λ| < 1`` (discrete). An empty list means (A, B)
    is stabilizable. Detectability of (A, C) is the same test on (Aᵀ, Cᵀ).
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    n = A.shape[0]
    scale = max(1.0, np.abs(A).max(), np.abs(B).max())
    bad = []
    for lam in la.eigvals(A):
        stable = abs(lam) < 1 - _TOL if discrete else lam.real < -_TOL
        if stable:
            continue
        M = np.hstack([A - lam * np.eye(n), B])
        if la.svdvals(M)[-1] < 1e-9 * scale:  # M is n x (n+m): n singular values
            bad.append(complex(lam))
    return bad


def _mode_text(modes: list[complex]) -> str:
    return ", ".join(f"{z.real:.6g}{z.imag:+.6g}j" if abs(z.imag) > 0 else f"{z.real:.6g}" for z in modes)


def check_stabilizable_detectable(A: np.ndarray, B: np.ndarray, Q: np.ndarray, *, discrete: bool) -> None:
    """Raise ``ValueError`` naming the mode(s) unless ``(A, B)`` is stabilizable and ``(A, Q^½)``
    detectable (PBH tests), the conditions for a stabilizing Riccati solution."""
    bad = pbh_uncontrollable_modes(A, B, discrete=discrete)
    if bad:
        raise ValueError(
            f"(A, B) is not stabilizable: the mode(s) λ = {_mode_text(bad)} fail the PBH test "
            "rank [A - λI, B] = n; no input reaches them"
        )
    w, V = la.eigh(Q)
    Q_half = (V * np.sqrt(np.clip(w, 0, None))) @ V.T
    bad = pbh_uncontrollable_modes(A.T, Q_half.T, discrete=discrete)
    if bad:
        raise ValueError(
            f"(A, Q^½) is not detectable: the mode(s) λ = {_mode_text(bad)} are not weighted by Q "
            "(PBH test); give them a positive weight"
        )


def controllability_rank(A: np.ndarray, B: np.ndarray) -> int:
    """Rank of the controllability matrix ``[B, AB, …, A^{n-1}B]`` (relative tolerance 1e-10)."""
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float).reshape(A.shape[0], -1)
    blocks, Ak_B = [], B
    for _ in range(A.shape[0]):
        blocks.append(Ak_B)
        Ak_B = A @ Ak_B
    C = np.hstack(blocks)
    sv = la.svdvals(C)
    return int(np.sum(sv > 1e-10 * sv[0])) if sv[0] > 0 else 0


def spectral_radius(eigenvalues: np.ndarray) -> float:
    """Largest eigenvalue magnitude."""
    return float(np.max(np.abs(eigenvalues)))


def discretize(A: np.ndarray, B: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold discretization of ``ẋ = A x + B u`` (what ``scipy.signal.cont2discrete(...,
    method="zoh")`` computes): ``A_d = e^{A dt}``, ``B_d = ∫₀^dt e^{Aτ} dτ B``.

    Parameters
    ----------
    A : ndarray, shape (n, n)
        Continuous state matrix, 1/s.
    B : ndarray, shape (n, m)
        Continuous input matrix (state units per second per input unit).
    dt : float
        Sampling (control) period, s; positive and finite.

    Returns
    -------
    A_d : ndarray, shape (n, n)
    B_d : ndarray, shape (n, m)
        The discrete model ``x_{k+1} = A_d x_k + B_d u_k`` with ``u`` held over each period.

    Raises
    ------
    ValueError
        On a non-positive or non-finite ``dt``, or non-finite matrices.
    """
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a positive period in seconds, got {dt}")
    A = _as_matrix("A", A)
    B = _as_matrix("B", B).reshape(A.shape[0], -1)
    n, m = B.shape
    # exp([[A, B], [0, 0]] dt) = [[A_d, B_d], [0, I]]  (what scipy.signal.cont2discrete "zoh" computes)
    E = la.expm(np.block([[A, B], [np.zeros((m, n)), np.zeros((m, m))]]) * dt)
    return E[:n, :n], E[:n, n:]


def lqr(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray):
    """Continuous-time LQR: ``K = R⁻¹BᵀP`` with ``AᵀP + PA − PBR⁻¹BᵀP + Q = 0`` (the CARE).

    Parameters
    ----------
    A : ndarray, shape (n, n)
        State matrix of ``ẋ = Ax + Bu``, 1/s.
    B : ndarray, shape (n, m)
        Input matrix.
    Q : ndarray, shape (n, n)
        State weight, symmetric positive semi-definite (in 1/state-unit²; Bryson's rule: ``1/max²``).
    R : ndarray, shape (m, m)
        Input weight, symmetric positive definite (1/input-unit²).

    Returns
    -------
    K : ndarray, shape (m, n)
        Gain of the law ``u = −Kx``.
    P : ndarray, shape (n, n)
        The stabilizing CARE solution.
    eigenvalues : ndarray, shape (n,)
        Of the closed loop ``A − BK`` (all with negative real part).

    Raises
    ------
    ValueError
        On malformed weights, or a pair that is not stabilizable / detectable (naming the mode).
    """
    A, B, Q, R = _check_design(A, B, Q, R)
    check_stabilizable_detectable(A, B, Q, discrete=False)
    P = la.solve_continuous_are(A, B, Q, R)
    K = la.solve(R, B.T @ P, assume_a="pos")
    return K, P, la.eigvals(A - B @ K)


def dlqr(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray):
    """Discrete-time LQR: ``K = (R + BᵀPB)⁻¹BᵀPA`` with ``P = Q + AᵀPA − AᵀPB(R + BᵀPB)⁻¹BᵀPA``.

    Parameters
    ----------
    A : ndarray, shape (n, n)
        Discrete state matrix of ``x_{k+1} = Ax_k + Bu_k`` (e.g. from :func:`discretize`).
    B : ndarray, shape (n, m)
        Discrete input matrix.
    Q : ndarray, shape (n, n)
        State weight, symmetric positive semi-definite (1/state-unit²).
    R : ndarray, shape (m, m)
        Input weight, symmetric positive definite (1/input-unit²).

    Returns
    -------
    K : ndarray, shape (m, n)
        Gain of the law ``u = −Kx``.
    P : ndarray, shape (n, n)
        The stabilizing DARE solution (the LQR cost-to-go ``xᵀPx``).
    eigenvalues : ndarray, shape (n,)
        Of the closed loop ``A − BK``, all with ``|λ| < 1``.

    Raises
    ------
    ValueError
        On malformed weights, a pair that is not stabilizable / detectable (naming the mode), or a
        closed loop that is not stable.
    """
    A, B, Q, R = _check_design(A, B, Q, R)
    check_stabilizable_detectable(A, B, Q, discrete=True)
    P = la.solve_discrete_are(A, B, Q, R)
    K = la.solve(R + B.T @ P @ B, B.T @ P @ A, assume_a="pos")
    eig = la.eigvals(A - B @ K)
    if spectral_radius(eig) >= 1:
        raise ValueError(f"discrete closed loop is not stable: spectral radius {spectral_radius(eig):.6f}")
    return K, P, eig
