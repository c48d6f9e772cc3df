"""B(zeta) of eq 10: analytic Jacobian and curvature against finite differences, invariants."""

from __future__ import annotations

import numpy as np
import pytest

from rtalloc import QuadParams, jacobian, residual_curvature, virtual_control


def _fd_jacobian(zeta: np.ndarray, p: QuadParams, h: float = 1e-6) -> np.ndarray:
    cols = [
        (virtual_control(zeta + h * e, p) - virtual_control(zeta - h * e, p)) / (2 * h)
        for e in np.eye(4)
    ]
    return np.column_stack(cols)


@pytest.mark.parametrize("seed", range(20))
def test_jacobian_matches_finite_differences(seed: int, params: QuadParams) -> None:
    rng = np.random.default_rng(seed)
    zeta = rng.uniform([-1.2, -1.2, -np.pi, 0.0], [1.2, 1.2, np.pi, 25.0])
    J = jacobian(zeta, params)
    assert J.shape == (3, 4)
    np.testing.assert_allclose(J, _fd_jacobian(zeta, params), atol=1e-7, rtol=1e-7)


@pytest.mark.parametrize("seed", range(20))
def test_curvature_matches_finite_differences_of_jacobian(seed: int, params: QuadParams) -> None:
    rng = np.random.default_rng(100 + seed)
    zeta = rng.uniform([-1.2, -1.2, -np.pi, 0.0], [1.2, 1.2, np.pi, 25.0])
    s = rng.normal(size=3) * 5.0
    C = residual_curvature(zeta, s, params)
    h = 1e-6
    # d/dzeta_k of (s' J) = sum_i s_i d2B_i/dzeta dzeta_k
    fd = np.column_stack(
        [
            (s @ jacobian(zeta + h * e, params) - s @ jacobian(zeta - h * e, params)) / (2 * h)
            for e in np.eye(4)
        ]
    )
    np.testing.assert_allclose(C, fd, atol=1e-6, rtol=1e-6)
    np.testing.assert_array_equal(C, C.T)


def test_hover_and_thrust_invariants(params: QuadParams) -> None:
    # Level at hover thrust: zero acceleration (eq 10).
    np.testing.assert_allclose(
        virtual_control([0, 0, 0.3, params.hover_thrust], params), 0.0, atol=1e-12
    )
    # |B + g e3| = U1/m for any attitude: the thrust magnitude does not depend on the angles.
    rng = np.random.default_rng(7)
    for _ in range(50):
        zeta = rng.uniform([-1, -1, -3, 0], [1, 1, 3, 20])
        acc = virtual_control(zeta, params) + np.array([0, 0, params.g])
        assert np.linalg.norm(acc) == pytest.approx(zeta[3] / params.mass, rel=1e-12)
    # Yaw does not change the vertical component.
    a = virtual_control([0.1, 0.2, 0.0, 7.0], params)
    b = virtual_control([0.1, 0.2, 1.0, 7.0], params)
    assert a[2] == pytest.approx(b[2], abs=1e-12)


def test_params_validation() -> None:
    with pytest.raises(ValueError, match="mass"):
        QuadParams(mass=0.0)
    with pytest.raises(ValueError, match="rotor_speed"):
        QuadParams(rotor_speed_min=500.0)
    p = QuadParams()
    assert 0.0 < p.hover_thrust < 20.0
    assert p.max_thrust == pytest.approx(20.03, abs=0.01)


@pytest.mark.parametrize("n", [1, 2, 3, 4])
def test_small_spd_solve_matches_numpy(n: int) -> None:
    from rtalloc.core.small_linalg import solve_spd

    rng = np.random.default_rng(n)
    M = rng.normal(size=(n, n))
    A = M @ M.T + 0.1 * np.eye(n)
    b = rng.normal(size=n)
    x = solve_spd(A.tolist(), b.tolist())
    assert x is not None
    np.testing.assert_allclose(x, np.linalg.solve(A, b), rtol=1e-10, atol=1e-12)
    indefinite = A - 10.0 * np.abs(A).max() * np.eye(n)
    assert solve_spd(indefinite.tolist(), b.tolist()) is None
