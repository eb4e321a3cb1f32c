"""Diagonally implicit Runge-Kutta methods whose stages are solved by Newton's method over the core.

An ESDIRK method (explicit first stage, singly diagonal) takes, for
``y' = F(y)``, the stages ``Y_0 = y0`` and for ``i >= 1``

    Y_i = base_i + gamma h F(Y_i),   base_i = y0 + h sum_{j<i} a_ij F(Y_j),

and, stiffly accurate, ``y1 = Y_{s-1}``. Every implicit stage is an implicit
Euler step of length ``tau = gamma h`` from ``base_i``: it is solved by
Newton's method, each iteration one solve of the core,
``(I - tau J(Y)) dY = base_i - Y + tau F(Y)`` (:mod:`integrator.methods.core`),
with the Jacobian at the current iterate. Solved to convergence, not
linearized once: on a stiff scene that rotates (a hanging chain swung at its
end), a linearized step extrapolates the rotation and stretches the stiff
springs (the Rosenbrock methods, BDF2 and the linearized SDIRK2 returned
strains of 1e4 at h = 0.05 s), while the converged stages stay on the
springs' lengths. Stage ``i`` starts from the converged ``Y_{i-1}``, with the
Jacobian (and the factorization, one ``tau`` for every stage) of the last
iterate before it: a predictor extrapolated along the stage's rate leaves
the stiff springs' lengths too and made Newton diverge at those steps. The
stage rate is taken as ``(Y_i - base_i) / tau`` (Hairer and Wanner IV.8),
which the Newton iterate satisfies exactly, instead of evaluating
``F(Y_i)``, which would amplify the iteration's residual by ``tau J``.

A stage whose iteration diverges or does not converge fails the step with
:class:`~integrator.errors.StepFailure` (adaptive stepping rejects it and
shrinks; fixed steps are split by the executor). The embedded estimate
``h sum (b_i - d_i) F_i`` is filtered through ``(I - tau J)^-1`` (as RADAU5:
the embedded method's ``R(-inf)`` is not 0, so the raw estimate is large on
stiff components that the method damps correctly).

On a linear problem Newton converges in one iteration and the method is the
DIRK map: :meth:`EsdirkMethod.linear_increment` follows from the tableau.
"""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction

import numpy as np

from ..errors import StepFailure
from ..kernels.esdirk import converged_by_contraction  # (one rule for both paths, written once)
from .base import MAX_HALVINGS, Method, StepResult, StepStats
from .core import linearize

#: Newton iterations of one stage before the step fails.
NEWTON_MAXITER = 20
#: Fixed steps: a stage has converged when every correction is at most this times ``1 + |Y|``.
NEWTON_TOL = 1e-10
#: Adaptive steps: ... at most this fraction of the step's error tolerance (the
#: estimate compares solutions whose difference is the tolerance: the iteration's
#: error is kept well below it).
NEWTON_TOL_FRACTION = 0.01
#: From the third iteration, a correction more than this many times the one before: diverging.
NEWTON_DIVERGENCE = 2.0


@dataclass(frozen=True)
class EsdirkTableau:
    """A stiffly accurate ESDIRK method: ``gamma``, the rows ``a[i]`` (``a_ij`` for ``j < i``; row 0 empty,
    the last row the weights ``b``) and the embedded weights ``d``, as exact fractions."""

    gamma: Fraction
    a: tuple
    d: tuple

    @property
    def stages(self) -> int:
        return len(self.a)

    def __post_init__(self):
        s = self.stages
        A = np.zeros((s, s))
        for i in range(1, s):
            A[i, :i] = [float(value) for value in self.a[i]]
            A[i, i] = float(self.gamma)
        b = A[-1].copy()
        object.__setattr__(self, "arrays", (A, b, b - np.array([float(value) for value in self.d])))


class EsdirkMethod(Method):
    """An ESDIRK method given by its class attribute ``tableau``, stages solved by Newton's method."""

    tableau: EsdirkTableau
    compiled = True
    kernel_family = "esdirk"

    @property
    def work_factor(self) -> float:
        """Newton's iterations on each implicit stage, about two (one to three at small and large steps; see
        :attr:`Method.work_factor`)."""
        return 2.0 * (self.tableau.stages - 1)

    def kernel_coefficients(self, kernels):
        """The method as the kernels' :class:`~integrator.kernels.data.EsdirkCoefficients`."""
        A, _, e = self.tableau.arrays
        return kernels.EsdirkCoefficients(a=A, e=e, gamma=float(self.tableau.gamma), max_iterations=NEWTON_MAXITER,
                                          fixed_tolerance=NEWTON_TOL, newton_fraction=NEWTON_TOL_FRACTION,
                                          divergence=NEWTON_DIVERGENCE, error_order=int(self.error_order))

    def compiled_interval(self, kernels, scene, layout):
        return kernels.halving_interval.prepared(max_halvings=MAX_HALVINGS, scene=scene, layout=layout,
                                                 esdirk=self.compiled_coefficients(kernels))

    def step(self, dynamics, state, h, memory=None, *, solver=None, error_norm=None) -> StepResult:
        A, b, e = self.tableau.arrays
        gamma = A[1, 1]
        tau = gamma * h
        lin = linearize(dynamics, state, solver)
        y0 = lin.y0
        tolerance = NEWTON_TOL if error_norm is None else NEWTON_TOL_FRACTION * error_norm.tolerance
        stages = np.empty((A.shape[0], y0.shape[0]))
        stages[0] = lin.rate0 if lin.order == 1 else _unweighted(lin, lin.rate0)
        Y, iterations, linear_iterations = y0, 0, 0
        at_linearization = True  # whether Y is the point lin was made at (its rate is then lin.rate0)
        for i in range(1, A.shape[0]):
            base = y0 + h * (A[i, :i] @ stages[:i])
            previous = None
            for k in range(NEWTON_MAXITER):
                if k:  # the Jacobian at the current iterate (the first iteration keeps the last stage's)
                    linear_iterations += lin.linear_iterations
                    lin = linearize(dynamics, lin.unpack(Y), solver)
                    at_linearization = True
                rate = lin.rate0 if at_linearization else lin.rate(Y)
                at_linearization = False
                correction = lin.solve(lin.weight(base - Y) + tau * rate, tau)
                iterations += 1
                Y = Y + correction
                with np.errstate(over="ignore", invalid="ignore"):
                    size = float(np.max(np.abs(correction) / (1.0 + np.abs(Y)))) if Y.size else 0.0
                if not np.isfinite(size) or (k >= 2 and size > NEWTON_DIVERGENCE * previous):
                    raise self._failure("diverges", i, h, linear_iterations + lin.linear_iterations, iterations)
                if size <= tolerance or (k >= 1 and converged_by_contraction(size, previous, tolerance)):
                    break
                previous = size
            else:
                raise self._failure("did not converge", i, h, linear_iterations + lin.linear_iterations, iterations)
            stages[i] = (Y - base) / tau
        error = None
        if error_norm is not None:
            estimate = lin.solve(lin.weight(h * (e @ stages)), tau)
            error = error_norm(estimate, y0, Y)
        stats = StepStats(linear_iterations + lin.linear_iterations, iterations, at_rest=lin.at_rest,
                          fell_back=lin.fell_back)
        return StepResult(lin.unpack(Y), stats, error)

    def _failure(self, what: str, stage: int, h: float, linear_iterations: int, iterations: int) -> StepFailure:
        return StepFailure(f"{self.name}: the Newton iteration of stage {stage} {what} at the step {h:g} s; "
                           "reduce `h` or set a `tolerance`", linear_iterations=linear_iterations,
                           newton_iterations=iterations)

    def linear_increment(self, h, A):
        """``Psi`` of the DIRK map on ``y' = A y + w``: ``F_i = R_i (A y0 + w)`` with ``R_0 = I`` and
        ``(I - gamma h A) R_i = I + h A sum_{j<i} a_ij R_j``; ``Psi = h sum_i b_i R_i``."""
        coefficients, b, _ = self.tableau.arrays
        A = np.asarray(A)
        identity = np.eye(A.shape[0], dtype=A.dtype)
        matrix = identity - coefficients[1, 1] * h * A
        rates = [identity]
        for i in range(1, coefficients.shape[0]):
            explicit = sum((coefficients[i, j] * rates[j] for j in range(i) if coefficients[i, j]), 0 * identity)
            rates.append(np.linalg.solve(matrix, identity + h * (A @ explicit)))
        return h * sum(weight * rate for weight, rate in zip(b, rates) if weight)


def _unweighted(lin, weighted_rate: np.ndarray) -> np.ndarray:
    """``F(y) = (v, M^-1 f)`` from the weighted rate ``(v, f)``, pinned dofs at rest."""
    n = lin.n
    rate = np.zeros_like(weighted_rate)
    rate[:n] = weighted_rate[:n]
    rate[n + lin.free] = weighted_rate[n + lin.free] / lin.mass[lin.free]
    return rate


def _fractions(*values) -> tuple:
    return tuple(Fraction(value) for value in values)


#: Kennedy and Carpenter's ESDIRK4(3)6L[2]SA (the implicit part of ARK4(3)6L[2]SA, NASA/TM-2001-211038;
#: SUNDIALS' ARK436L2SA_DIRK_6_3_4): order 4, embedded order 3, L-stable, stiffly accurate, stage order 2.
ESDIRK4_TABLEAU = EsdirkTableau(
    gamma=Fraction(1, 4),
    a=((),
       _fractions("1/4"),
       _fractions("8611/62500", "-1743/31250"),
       _fractions("5012029/34652500", "-654441/2922500", "174375/388108"),
       _fractions("15267082809/155376265600", "-71443401/120774400", "730878875/902184768", "2285395/8070912"),
       _fractions("82889/524892", "0", "15625/83664", "69875/102672", "-2260/8211")),
    d=_fractions("4586570599/29645900160", "0", "178811875/945068544", "814220225/1159782912",
                 "-3700637/11593932", "61727/225920"),
)


class Esdirk4(EsdirkMethod):
    """Kennedy and Carpenter's ESDIRK4(3)6L[2]SA, five implicit stages solved by Newton's method.

    Order 4 with an embedded order-3 estimate; A- and L-stable and stiffly
    accurate (``R(-inf) = 0``): stiff modes are damped, not carried. Each
    iteration of a stage evaluates the force and Jacobian and factorizes
    ``I - h/4 J`` once; on the swung stiff chain a step of 0.05 s takes
    about 24 iterations (965 over its 40 steps, 1109 before the contraction
    test, :func:`~integrator.kernels.esdirk.converged_by_contraction`) and
    stays on the springs' lengths. Newton with the Jacobian kept while the
    corrections were small, or kept for a whole stage, was measured too:
    kept for the stage it diverged (210 of 40 steps redone at h = 0.05 s),
    kept below corrections of 1e-3 it saved 8% of the work.
    """

    name = "esdirk4"
    tableau = ESDIRK4_TABLEAU
    order = 4
    error_order = 3
    l_stable = True
    linear_map_available = True
    stability = "A- and L-stable, stiffly accurate; stages solved by Newton's method (fails loudly if it does not converge)"
