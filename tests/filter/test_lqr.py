"""LQR design core: the seed example, agreement with python-control, and refusals."""

import control
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp
from scipy.signal import cont2discrete

from filter.lqr import controllability_rank, discretize, dlqr, lqr

G, M, m, L = 9.81, 1.0, 0.1, 0.5


def seed_cartpole():
    """The point-mass cart-pole of DESIGN.md (state [x, xd, th, thd])."""
    A = np.zeros((4, 4))
    A[0, 1] = A[2, 3] = 1.0
    A[1, 2] = m * G / M
    A[3, 2] = (M + m) * G / (M * L)
    B = np.array([[0.0], [1 / M], [0.0], [1 / (M * L)]])
    return A, B


def test_seed_example_gain_and_eigenvalues():
    A, B = seed_cartpole()
    K, P, eig = lqr(A, B, np.diag([1.0, 1.0, 10.0, 1.0]), np.array([[0.1]]))
    np.testing.assert_allclose(K, [[-3.16, -5.72, 46.03, 10.41]], atol=0.006)
    np.testing.assert_allclose(sorted(eig.real), [-8.8, -3.35, -1.7, -1.24], atol=0.01)
    assert np.allclose(eig.imag, 0, atol=1e-6) or np.all(eig.real < 0)
    np.testing.assert_allclose(A.T @ P + P @ A - P @ B @ B.T @ P / 0.1 + np.diag([1, 1, 10, 1]), 0, atol=1e-8)


def test_seed_example_euler_rollout():
    A, B = seed_cartpole()
    K, _, _ = lqr(A, B, np.diag([1.0, 1.0, 10.0, 1.0]), np.array([[0.1]]))
    x = np.array([0.0, 0.0, 0.2, 0.0])
    for _ in range(500):
        x = x + 0.01 * (A @ x - B @ (K @ x))
    assert x[2] == pytest.approx(0.0010, abs=5e-5)


def _stabilizable_system(seed: int, n: int, k: int):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n))
    B = rng.normal(size=(n, k))
    Q = np.diag(rng.uniform(0.1, 10.0, n))
    R = np.diag(rng.uniform(0.1, 10.0, k))
    return A, B, Q, R


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31), n=st.integers(1, 6), k=st.integers(1, 3))
def test_lqr_matches_python_control(seed, n, k):
    A, B, Q, R = _stabilizable_system(seed, n, k)
    K, P, eig = lqr(A, B, Q, R)
    K_c, P_c, eig_c = control.lqr(A, B, Q, R)
    np.testing.assert_allclose(K, K_c, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(P, P_c, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(np.sort_complex(eig), np.sort_complex(eig_c), rtol=1e-6, atol=1e-8)
    assert np.all(eig.real < 0)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31), n=st.integers(1, 6), k=st.integers(1, 3), dt=st.floats(1e-3, 0.1))
def test_dlqr_matches_python_control(seed, n, k, dt):
    A, B, Q, R = _stabilizable_system(seed, n, k)
    A_d, B_d = discretize(A, B, dt)
    K, P, eig = dlqr(A_d, B_d, Q, R)
    K_c, P_c, eig_c = control.dlqr(A_d, B_d, Q, R)
    np.testing.assert_allclose(K, K_c, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(P, P_c, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(np.sort_complex(eig), np.sort_complex(eig_c), rtol=1e-5, atol=1e-7)
    assert np.max(np.abs(eig)) < 1


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31), n=st.integers(1, 6), k=st.integers(1, 3), dt=st.floats(1e-3, 0.5))
def test_discretize_matches_scipy_zoh(seed, n, k, dt):
    A, B, _, _ = _stabilizable_system(seed, n, k)
    A_ref, B_ref, *_ = cont2discrete((A, B, np.eye(n), np.zeros((n, k))), dt, method="zoh")
    A_d, B_d = discretize(A, B, dt)
    np.testing.assert_allclose(A_d, A_ref, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(B_d, B_ref, rtol=1e-9, atol=1e-10)


def test_discretize_integrates_the_flow():
    """x(dt) from x0 under constant u, by a fine Runge-Kutta integration, equals A_d x0 + B_d u."""
    A, B = seed_cartpole()
    x0, u, dt = np.array([0.1, -0.2, 0.05, 0.3]), np.array([2.0]), 0.05
    sol = solve_ivp(lambda t, x: A @ x + B @ u, (0, dt), x0, rtol=1e-12, atol=1e-14)
    A_d, B_d = discretize(A, B, dt)
    np.testing.assert_allclose(A_d @ x0 + B_d @ u, sol.y[:, -1], atol=1e-10)


def test_uncontrollable_unstable_mode_is_refused_by_name():
    A = np.diag([1.5, -1.0])  # the mode at +1.5 gets no input
    B = np.array([[0.0], [1.0]])
    with pytest.raises(ValueError, match=r"not stabilizable.*λ = 1\.5"):
        lqr(A, B, np.eye(2), np.eye(1))
    A_d, B_d = discretize(A, B, 0.01)
    with pytest.raises(ValueError, match=r"not stabilizable.*1\.01511"):
        dlqr(A_d, B_d, np.eye(2), np.eye(1))
    assert controllability_rank(A, B) == 1


def test_uncontrollable_but_stable_mode_is_accepted():
    A = np.diag([-2.0, 1.0])
    B = np.array([[0.0], [1.0]])
    K, _, eig = lqr(A, B, np.eye(2), np.eye(1))
    assert np.all(eig.real < 0)


def test_undetectable_mode_is_refused_by_name():
    A = np.array([[0.0, 1.0], [0.0, 0.0]])
    B = np.array([[0.0], [1.0]])
    with pytest.raises(ValueError, match="not detectable"):
        lqr(A, B, np.diag([0.0, 1.0]), np.eye(1))


@pytest.mark.parametrize(
    ("Q", "R", "match"),
    [
        (np.diag([1.0, -1.0]), np.eye(1), "positive semi-definite"),
        (np.array([[1.0, 2.0], [0.0, 1.0]]), np.eye(1), "symmetric"),
        (np.eye(2), np.zeros((1, 1)), "positive definite"),
        (np.eye(3), np.eye(1), r"Q must have shape \(2, 2\)"),
        (np.eye(2), np.array([[np.nan]]), "non-finite"),
    ],
)
def test_bad_weights_are_refused(Q, R, match):
    A = np.array([[0.0, 1.0], [0.0, 0.0]])
    B = np.array([[0.0], [1.0]])
    with pytest.raises(ValueError, match=match):
        lqr(A, B, Q, R)


def test_bad_period_is_refused():
    with pytest.raises(ValueError, match="positive period"):
        discretize(np.eye(2), np.ones((2, 1)), 0.0)
