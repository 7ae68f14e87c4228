"""The generic Levenberg-Marquardt solver ([Nguyen thesis], Appendix A) on problems with
known answers."""
from __future__ import annotations

import numpy as np
import pytest

from stereo_dic.core.calibration.levenberg_marquardt import (
    BlockJacobian,
    LMSettings,
    levenberg_marquardt,
    numerical_jacobian,
    shared_covariance,
)
from stereo_dic.errors import InputError


def test_rosenbrock_from_the_usual_start() -> None:
    def res(x):
        return np.array([10 * (x[1] - x[0] ** 2), 1 - x[0]])

    def jac(x):
        return np.array([[-20 * x[0], 10.0], [-1.0, 0.0]])

    out = levenberg_marquardt(res, [-1.2, 1.0], jacobian=jac)
    np.testing.assert_allclose(out.x, [1.0, 1.0], atol=1e-8)
    assert out.converged and out.cost < 1e-16
    assert out.initial_cost > 1.0


def test_exponential_fit_with_numerical_jacobian_recovers_truth() -> None:
    rng = np.random.default_rng(0)
    t = np.linspace(0, 4, 200)
    truth = np.array([2.5, -1.3, 0.4])
    y = truth[0] * np.exp(truth[1] * t) + truth[2] + rng.normal(0, 1e-3, t.size)
    out = levenberg_marquardt(lambda p: p[0] * np.exp(p[1] * t) + p[2] - y, [1.0, -0.5, 0.0])
    np.testing.assert_allclose(out.x, truth, atol=5e-3)
    assert out.cost == pytest.approx(float(np.sum((out.residuals) ** 2)))
    assert np.sqrt(out.cost / t.size) == pytest.approx(1e-3, rel=0.2)


def test_damping_schedule_of_appendix_a() -> None:
    # A linear problem is solved by one Gauss-Newton step: lambda=1e-3 is accepted at once
    # and divided by 10.
    A = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    b = np.array([1.0, 2.0, 2.0])
    out = levenberg_marquardt(lambda x: A @ x - b, np.zeros(2), jacobian=lambda x: A,
                              settings=LMSettings(max_iterations=1))
    assert out.iterations == 1 and out.evaluations == 2
    assert out.final_lambda == pytest.approx(1e-4)
    np.testing.assert_allclose(out.x, np.linalg.lstsq(A, b, rcond=None)[0], rtol=1e-2)


def test_failed_steps_raise_lambda() -> None:
    # A start far on the steep side of x^4 makes the first steps overshoot unless damped.
    calls = []

    def res(x):
        calls.append(x.copy())
        return np.array([x[0] ** 4 - 1.0])

    out = levenberg_marquardt(res, [3.0], jacobian=lambda x: np.array([[4 * x[0] ** 3]]))
    assert out.x[0] == pytest.approx(1.0, abs=1e-6)
    assert out.evaluations >= out.iterations + 1


def _block_problem(rng, n_blocks=6, rows=12, n_shared=3, n_block=2):
    """A separable nonlinear problem: shared (a, b, c), per-block (u, v)."""
    truth_s = np.array([1.5, -0.7, 0.3])
    truth_b = rng.normal(0, 1, (n_blocks, n_block))
    t = np.linspace(-1, 1, rows)

    def model(x):
        s, blocks = x[:n_shared], x[n_shared:].reshape(n_blocks, n_block)
        out = []
        for u, v in blocks:
            out.append(s[0] * np.sin(u * t + v) + s[1] * t + s[2] * u * v)
        return np.concatenate(out)

    x_true = np.concatenate([truth_s, truth_b.ravel()])
    y = model(x_true) + rng.normal(0, 1e-4, n_blocks * rows)

    def res(x):
        return model(x) - y

    def jac_block(x):
        J = numerical_jacobian(res, x)
        slices = [slice(k * rows, (k + 1) * rows) for k in range(n_blocks)]
        blocks = [J[sl, n_shared + k * n_block: n_shared + (k + 1) * n_block]
                  for k, sl in enumerate(slices)]
        return BlockJacobian(J[:, :n_shared], blocks, slices)

    return res, jac_block, x_true


def test_block_solver_equals_dense_solver() -> None:
    rng = np.random.default_rng(1)
    res, jac_block, x_true = _block_problem(rng)
    x0 = x_true + rng.normal(0, 0.05, x_true.size)
    dense = levenberg_marquardt(res, x0, jacobian=lambda x: jac_block(x).to_dense())
    block = levenberg_marquardt(res, x0, jacobian=jac_block)
    np.testing.assert_allclose(block.x, dense.x, atol=1e-9)
    assert block.iterations == dense.iterations
    np.testing.assert_allclose(block.x, x_true, atol=1e-3)
    J = jac_block(block.x)
    cov_dense = np.linalg.inv(J.to_dense().T @ J.to_dense())[:3, :3]
    np.testing.assert_allclose(shared_covariance(J), cov_dense, rtol=1e-6)


def test_block_jacobian_to_dense_layout() -> None:
    J = BlockJacobian(np.ones((4, 1)), [np.full((2, 2), 2.0), np.full((2, 1), 3.0)],
                      [slice(0, 2), slice(2, 4)])
    assert J.shape == (4, 4)
    np.testing.assert_array_equal(J.to_dense(), [[1, 2, 2, 0], [1, 2, 2, 0],
                                                 [1, 0, 0, 3], [1, 0, 0, 3]])


def test_unused_parameter_does_not_break_the_solve() -> None:
    out = levenberg_marquardt(lambda x: np.array([x[0] - 2.0, x[0] + 1.0]), [0.0, 5.0])
    assert out.x[0] == pytest.approx(0.5)
    assert out.x[1] == pytest.approx(5.0)


def test_bad_start_and_settings_raise() -> None:
    with pytest.raises(InputError):
        levenberg_marquardt(lambda x: np.array([np.nan]), [0.0])
    with pytest.raises(InputError):
        LMSettings(lambda_factor=1.0)


def test_covariance_of_a_weakly_observed_parameter_is_not_truncated() -> None:
    # columns 1e6 and 1e-4 apart (a pose column next to a narrow lens' k3): the normal matrix
    # spans 1e20, beyond pinv's cut-off unless the columns are scaled first
    rng = np.random.default_rng(4)
    A = rng.normal(size=(40, 3))
    scales = np.array([1e6, 1.0, 1e-4])
    exact = np.linalg.inv(A.T @ A) / np.outer(scales, scales)
    np.testing.assert_allclose(shared_covariance(A * scales), exact, rtol=1e-8)
    blocks = [rng.normal(size=(20, 2)) for _ in range(2)]
    J = BlockJacobian(A * scales, blocks, [slice(0, 20), slice(20, 40)])
    dense = np.linalg.inv(J.to_dense().T @ J.to_dense())
    assert shared_covariance(J)[2, 2] == pytest.approx(dense[2, 2], rel=1e-6)
