"""Levenberg-Marquardt least squares ([Nguyen thesis], Appendix A), with a block-sparse option.

The iteration follows the appendix: the normal equations ``N d = -J^T r`` are augmented to
``N'_ij = (1 + delta_ij lambda) N_ij``; lambda starts at 1e-3, is divided by 10 after a step
that lowers the error and multiplied by 10 (and the step solved again) after one that raises it.

Hand-written rather than taken from scipy (not a runtime dependency) and because bundle
adjustment needs the block structure: many small per-view blocks (a target pose each) that
touch only their own residuals, plus a few shared parameters (intrinsics, stereo transform)
that touch all of them. ``BlockJacobian`` carries that structure and the step is solved through
the Schur complement of the block-diagonal part, so 50 views cost little more than 5.
"""
from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from stereo_dic.errors import InputError


@dataclass(frozen=True)
class LMSettings:
    """Stopping rules and the damping schedule of Appendix A."""

    max_iterations: int = 100
    lambda_init: float = 1e-3
    lambda_factor: float = 10.0
    lambda_max: float = 1e12
    cost_tolerance: float = 1e-12   # stop when the relative decrease of the cost is below this
    step_tolerance: float = 1e-12   # stop when |dx| < step_tolerance * (|x| + step_tolerance)
    gradient_tolerance: float = 0.0  # stop when max |J^T r| is at most this

    def __post_init__(self) -> None:
        if self.max_iterations < 1:
            raise InputError("LMSettings.max_iterations must be at least 1")
        if self.lambda_init <= 0 or self.lambda_factor <= 1:
            raise InputError("LMSettings needs lambda_init > 0 and lambda_factor > 1")


@dataclass(frozen=True)
class LMResult:
    x: np.ndarray
    residuals: np.ndarray
    cost: float            # sum of squared residuals at x
    initial_cost: float
    iterations: int        # accepted steps
    evaluations: int       # residual evaluations
    converged: bool
    message: str
    final_lambda: float


@dataclass(frozen=True)
class BlockJacobian:
    """A Jacobian ``[shared | block_0 | block_1 | ...]`` whose blocks touch disjoint rows.

    ``shared`` is the dense (m, n_shared) part; ``blocks[b]`` is the dense Jacobian of the rows
    ``row_slices[b]`` with respect to block b's own parameters. The parameter vector is ordered
    the same way: shared parameters first, then each block's in turn.
    """

    shared: np.ndarray
    blocks: Sequence[np.ndarray]
    row_slices: Sequence[slice]

    @property
    def shape(self) -> tuple[int, int]:
        return self.shared.shape[0], self.shared.shape[1] + sum(b.shape[1] for b in self.blocks)

    def to_dense(self) -> np.ndarray:
        m, n = self.shape
        out = np.zeros((m, n))
        out[:, : self.shared.shape[1]] = self.shared
        col = self.shared.shape[1]
        for block, rows in zip(self.blocks, self.row_slices, strict=True):
            out[rows, col: col + block.shape[1]] = block
            col += block.shape[1]
        return out


Jacobian = np.ndarray | BlockJacobian


def numerical_jacobian(fun: Callable[[np.ndarray], np.ndarray], x: np.ndarray, *,
                       step: float = 1e-7) -> np.ndarray:
    """Central-difference Jacobian, for problems without an analytic one."""
    x = np.asarray(x, dtype=np.float64)
    columns = []
    for i in range(x.size):
        h = step * max(1.0, abs(x[i]))
        xp, xm = x.copy(), x.copy()
        xp[i] += h
        xm[i] -= h
        columns.append((np.asarray(fun(xp)) - np.asarray(fun(xm))) / (2 * h))
    return np.stack(columns, axis=1)


class _DenseNormal:
    """Normal equations of a dense Jacobian, formed once per accepted point."""

    def __init__(self, J: np.ndarray, r: np.ndarray) -> None:
        self.N = J.T @ J
        self.g = J.T @ r
        self.diag = _safe_diagonal(np.diag(self.N))

    def gradient_norm(self) -> float:
        return float(np.max(np.abs(self.g))) if self.g.size else 0.0

    def solve(self, lam: float) -> np.ndarray:
        A = self.N + np.diag(lam * self.diag)
        return -_solve_spd(A, self.g)


class _BlockNormal:
    """Normal equations of a BlockJacobian, solved through the Schur complement."""

    def __init__(self, J: BlockJacobian, r: np.ndarray) -> None:
        G = J.shared
        self.U = G.T @ G
        self.gs = G.T @ r
        self.W, self.V, self.gb = [], [], []
        for B, rows in zip(J.blocks, J.row_slices, strict=True):
            self.W.append(G[rows].T @ B)
            self.V.append(B.T @ B)
            self.gb.append(B.T @ r[rows])
        full_diag = np.concatenate([np.diag(self.U)] + [np.diag(v) for v in self.V])
        scale = _safe_diagonal(full_diag)
        self.dU = scale[: self.U.shape[0]]
        splits = np.cumsum([self.U.shape[0]] + [v.shape[0] for v in self.V])
        self.dV = [scale[a:b] for a, b in zip(splits[:-1], splits[1:], strict=True)]

    def gradient_norm(self) -> float:
        parts = [np.abs(self.gs)] + [np.abs(g) for g in self.gb]
        return float(max((p.max() for p in parts if p.size), default=0.0))

    def solve(self, lam: float) -> np.ndarray:
        S = self.U + np.diag(lam * self.dU)
        rhs = -self.gs.copy()
        v_inv_w, v_inv_g = [], []
        for W, V, g, d in zip(self.W, self.V, self.gb, self.dV, strict=True):
            Va = V + np.diag(lam * d)
            sol = _solve_spd(Va, np.column_stack([W.T, g]))
            v_inv_w.append(sol[:, :-1])
            v_inv_g.append(sol[:, -1])
            S -= W @ sol[:, :-1]
            rhs += W @ sol[:, -1]
        ds = _solve_spd(S, rhs) if S.size else np.zeros(0)
        steps = [ds]
        for vw, vg in zip(v_inv_w, v_inv_g, strict=True):
            steps.append(-vg - vw @ ds)
        return np.concatenate(steps)


def _safe_diagonal(diag: np.ndarray) -> np.ndarray:
    # Marquardt's (1 + lambda) N_ii vanishes for a parameter nothing depends on; a floor keeps
    # the augmented matrix invertible without changing well-posed problems.
    floor = 1e-12 * max(float(np.max(diag)) if diag.size else 1.0, 1e-300)
    return np.maximum(diag, floor)


def _solve_spd(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    try:
        L = np.linalg.cholesky(A)
        y = np.linalg.solve(L, b)
        return np.linalg.solve(L.T, y)
    except np.linalg.LinAlgError:
        return np.linalg.lstsq(A, b, rcond=None)[0]


def _normal_equations(J: Jacobian, r: np.ndarray):
    if isinstance(J, BlockJacobian):
        return _BlockNormal(J, r)
    return _DenseNormal(np.asarray(J, dtype=np.float64), r)


def levenberg_marquardt(
    residuals: Callable[[np.ndarray], np.ndarray],
    x0: np.ndarray,
    *,
    jacobian: Callable[[np.ndarray], Jacobian] | None = None,
    settings: LMSettings | None = None,
) -> LMResult:
    """Minimise ``sum(residuals(x)**2)`` from ``x0``.

    ``jacobian(x)`` returns d residuals / dx as a dense array or a ``BlockJacobian``; without it
    a central-difference Jacobian is used. Non-finite residuals count as a failed step.
    """
    settings = settings or LMSettings()
    x = np.array(x0, dtype=np.float64).ravel()
    jac = jacobian or (lambda v: numerical_jacobian(residuals, v))
    r = np.asarray(residuals(x), dtype=np.float64).ravel()
    if not np.all(np.isfinite(r)):
        raise InputError("Levenberg-Marquardt: the residuals are not finite at the start point")
    cost = float(r @ r)
    initial_cost, evaluations, iterations = cost, 1, 0
    lam = settings.lambda_init
    message, converged = "maximum number of iterations reached", False
    while iterations < settings.max_iterations:
        normal = _normal_equations(jac(x), r)
        if normal.gradient_norm() <= settings.gradient_tolerance:
            message, converged = "gradient below tolerance", True
            break
        accepted = False
        while lam <= settings.lambda_max:
            step = normal.solve(lam)
            x_new = x + step
            r_new = np.asarray(residuals(x_new), dtype=np.float64).ravel()
            evaluations += 1
            cost_new = float(r_new @ r_new) if np.all(np.isfinite(r_new)) else np.inf
            if cost_new < cost:
                accepted = True
                break
            lam *= settings.lambda_factor
        if not accepted:
            message, converged = "no step lowers the cost (at a minimum)", True
            break
        decrease = (cost - cost_new) / max(cost, 1e-300)
        x, r, cost = x_new, r_new, cost_new
        iterations += 1
        lam = max(lam / settings.lambda_factor, 1e-15)
        small_step = np.linalg.norm(step) < settings.step_tolerance * (
            np.linalg.norm(x) + settings.step_tolerance)
        if decrease < settings.cost_tolerance or small_step or cost == 0.0:
            message, converged = "cost change or step below tolerance", True
            break
    return LMResult(x=x, residuals=r, cost=cost, initial_cost=initial_cost,
                    iterations=iterations, evaluations=evaluations, converged=converged,
                    message=message, final_lambda=lam)


def shared_covariance(J: Jacobian) -> np.ndarray:
    """(J^T J)^-1 restricted to the shared parameters (all of them for a dense J).

    Multiply by the residual variance to get the parameters' covariance. For a BlockJacobian
    this is the inverse of the Schur complement, i.e. the blocks are marginalised out.
    """
    # Columns are scaled to unit norm first (J D), then (J^T J)^-1 = D ((J D)^T (J D))^-1 D:
    # the same inverse, but pinv no longer truncates a weakly observed parameter (e.g. k3 of a
    # narrow lens, whose column is ~1e-6 of a pose column) to a false zero variance.
    if isinstance(J, BlockJacobian):
        d = _unit_scales(J.shared)
        scaled = BlockJacobian(J.shared * d, [b * _unit_scales(b) for b in J.blocks],
                               J.row_slices)
        normal = _BlockNormal(scaled, np.zeros(J.shape[0]))
        S = normal.U.copy()
        for W, V in zip(normal.W, normal.V, strict=True):
            S -= W @ np.linalg.pinv(V) @ W.T
        return np.linalg.pinv(S) * np.outer(d, d)
    J = np.asarray(J, dtype=np.float64)
    d = _unit_scales(J)
    Js = J * d
    return np.linalg.pinv(Js.T @ Js) * np.outer(d, d)


def _unit_scales(A: np.ndarray) -> np.ndarray:
    norms = np.linalg.norm(A, axis=0)
    return np.where(norms > 0, 1.0 / np.where(norms > 0, norms, 1.0), 1.0)
