"""Rosenbrock (linearly implicit Runge-Kutta) methods: one class over the core, methods as tableaus.

A method is a :class:`RosenbrockTableau` in Hairer and Wanner's transformed
form (Solving ODEs II, IV.7, eq. 7.25-7.27), which needs no products with
the Jacobian: with ``tau = gamma h`` and the Jacobian ``J`` of the step's
start, stage ``i`` solves

    (I - tau J) U_i = tau (f(Y_i) + sum_{j<i} (c_ij / h) U_j),   Y_i = y0 + sum_{j<i} a_ij U_j,

and ``y1 = y0 + sum_i m_i U_i``; the error estimate is ``sum_i e_i U_i``. All
stages share one matrix: one factorization per step
(:mod:`integrator.methods.core`). The autonomous form suffices here: the
input is held over a communication step.

Baraff's linearized implicit Euler is the one-stage member (``gamma = 1``,
``m = 1``). Stages after the first ``len(m)`` feed only the error estimate
and are computed only when one is asked for; with ``filter_error`` the
estimate is passed through ``(I - tau J)^-1`` once more (Shampine's filter,
as in RADAU5), which keeps it bounded on very stiff components that the
method damps correctly.

On a linear problem ``y' = A y + w`` every stage is a matrix function of
``h A`` applied to ``A y0 + w``, so :meth:`RosenbrockMethod.linear_increment`
follows from the tableau alone, and with it the stability function and the
closed forms.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

import math

from ..errors import StepFailure
from .core import linearize
from .base import MAX_HALVINGS, Method, StepResult


@dataclass(frozen=True)
class RosenbrockTableau:
    """Coefficients of a Rosenbrock method in transformed form.

    Attributes
    ----------
    gamma : float
        The diagonal: every stage solves with ``I - gamma h J``.
    a, c : tuple of tuples
        Row ``i`` holds ``a_ij`` / ``c_ij`` for ``j < i`` (row 0 is empty).
    m : tuple
        Weights of the solution over the first ``len(m)`` stages.
    e : tuple or None
        Weights of the error estimate over all stages (``None``: no estimate).
    new_rate : tuple of bool or None
        Whether stage ``i`` evaluates ``f(Y_i)``; ``False`` reuses stage ``i - 1``'s
        (``None``: every stage after the first does).
    filter_error : bool
        Pass the estimate through ``(I - gamma h J)^-1`` once more.
    guards_fixed_steps : bool
        Fixed steps are checked with the estimate (it must then come free:
        stages of the solution only) and split while it exceeds the state's
        scale.
    """

    gamma: float
    a: tuple
    c: tuple
    m: tuple
    e: tuple | None = None
    new_rate: tuple | None = None
    filter_error: bool = False
    guards_fixed_steps: bool = False

    @property
    def stages(self) -> int:
        return len(self.a)

    @property
    def solution_stages(self) -> int:
        return len(self.m)

    def evaluates_rate(self, i: int) -> bool:
        return i > 0 and (self.new_rate is None or self.new_rate[i])

    def __post_init__(self):
        # the coefficients as arrays (a and c square, zero above the diagonal), built once:
        # a step then forms every stage combination with one product
        s = self.stages
        a, c = np.zeros((s, s)), np.zeros((s, s))
        for i in range(s):
            a[i, :i], c[i, :i] = self.a[i], self.c[i]
        e = np.zeros(s) if self.e is None else np.array(self.e, dtype=float)
        object.__setattr__(self, "arrays", (a, c, np.array(self.m, dtype=float), e))
        object.__setattr__(self, "coupled", tuple(any(row) for row in self.c))
        # the same as flags for the kernels
        object.__setattr__(self, "rate_flags", np.array([self.evaluates_rate(i) for i in range(s)]))
        object.__setattr__(self, "coupled_flags", np.array(self.coupled))


class RosenbrockMethod(Method):
    """A Rosenbrock method given by its class attribute ``tableau`` (and ``order``, ``error_order``, ...)."""

    tableau: RosenbrockTableau

    def step(self, dynamics, state, h, memory=None, *, solver=None, error_norm=None) -> StepResult:
        self.check_system(dynamics)
        result, size = self._step(dynamics, state, h, solver, error_norm)
        if error_norm is None and self.tableau.guards_fixed_steps and not (math.isfinite(size) and size <= GUARD_LIMIT):
            # A linearized step far too long for a strongly nonlinear scene (a stiff cloth falling at
            # h = 1/60 with RODAS4) can return a state off by orders of magnitude and still finite; its
            # own error estimate, larger than 1 + |y0| (on a linear problem it never is), says so. The
            # executor redoes the step in halves.
            raise StepFailure(f"{self.name}: the step's own error estimate is {size:.3g} times the state's "
                              f"scale 1 + |y| (step {h:g} s)", linear_iterations=result.stats.linear_iterations)
        return result

    def _step(self, dynamics, state, h, solver, error_norm):
        """The step, and the largest ``|e_i| / (1 + |y0_i|)`` of its estimate when a guard asks for it."""
        t = self.tableau
        a, c, m, e = t.arrays
        lin = linearize(dynamics, state, solver)
        tau = t.gamma * h
        y0 = lin.y0
        with_error = (error_norm is not None or t.guards_fixed_steps) and t.e is not None
        stages = t.stages if with_error else t.solution_stages
        U = np.empty((stages, y0.shape[0]))  # stage i in row i: every combination is one product
        rate = lin.rate0
        for i in range(stages):
            if i:
                if t.evaluates_rate(i):
                    rate = lin.rate(y0 + a[i, :i] @ U[:i])
                rhs = rate + lin.weight((c[i, :i] / h) @ U[:i]) if t.coupled[i] else rate
            else:
                rhs = rate
            U[i] = lin.solve(tau * rhs, tau)
        y1 = y0 + m @ U[:t.solution_stages]
        error, size = None, 0.0
        if with_error:
            estimate = e @ U
            if t.filter_error:
                estimate = lin.solve(lin.weight(estimate), tau)
            if error_norm is not None:
                error = error_norm(estimate, y0, y1)
            with np.errstate(over="ignore", invalid="ignore"):
                size = float(np.max(np.abs(estimate) / (1.0 + np.abs(y0)))) if estimate.size else 0.0
        return StepResult(lin.unpack(y1), lin.stats(), error), size

    def linear_increment(self, h, A):
        """``Psi`` with ``y1 = y0 + Psi (A y0 + w)`` on ``y' = A y + w``, stage by stage from the tableau.

        Stage ``i`` is ``U_i = Ubar_i (A y0 + w)`` with
        ``(I / (gamma h) - A) Ubar_i = R_i + sum_j (c_ij / h) Ubar_j``, where the
        rate part ``R_i = I + A sum_j a_ij Ubar_j`` (or stage ``i - 1``'s when the
        stage reuses its rate); ``Psi = sum_i m_i Ubar_i``.
        """
        t = self.tableau
        A = np.asarray(A)
        d = A.shape[0]
        identity = np.eye(d, dtype=A.dtype)
        matrix = identity / (t.gamma * h) - A
        stages, rate = [], identity
        for i in range(t.solution_stages):
            if t.evaluates_rate(i):
                combined = _combine(t.a[i], stages)
                rate = identity if combined is None else identity + A @ combined
            coupling = _combine(t.c[i], stages, scale=1.0 / h)
            stages.append(np.linalg.solve(matrix, rate if coupling is None else rate + coupling))
        return _combine(t.m, stages)

    compiled = True
    linearized = True
    kernel_family = "rosenbrock"

    @property
    def work_factor(self) -> float:
        """One solve per stage of the solution, with one Jacobian (see :attr:`Method.work_factor`; implicit
        Euler's second stage is its error estimate, taken only when stepping adaptively)."""
        return float(self.tableau.solution_stages)

    def kernel_coefficients(self, kernels):
        """The tableau as the kernels' :class:`~integrator.kernels.data.RosenbrockCoefficients`, with its guard.

        (A method without an estimate steps fixed only; its ``error_order`` is given as 0.)
        """
        t = self.tableau
        a, c, m, e = t.arrays
        return kernels.RosenbrockCoefficients(
            a=a, c=c, m=m, e=e, gamma=float(t.gamma), new_rate=t.rate_flags, coupled=t.coupled_flags,
            filter_error=bool(t.filter_error), error_order=int(self.error_order or 0),
            guard=bool(t.guards_fixed_steps), guard_limit=GUARD_LIMIT, corrects=bool(self.corrects_refused_steps))

    def compiled_interval(self, kernels, scene, layout):
        return kernels.halving_interval.prepared(max_halvings=MAX_HALVINGS, scene=scene, layout=layout,
                                                 rosenbrock=self.compiled_coefficients(kernels))


#: A guarded fixed step whose estimate exceeds this multiple of ``1 + |y0|`` fails (and is split in two).
GUARD_LIMIT = 1.0


def _combine(weights, vectors, *, scale: float = 1.0):
    """``scale * sum_j weights[j] vectors[j]`` over the nonzero weights (``None`` when none is)."""
    total = None
    for weight, vector in zip(weights, vectors):
        if weight:
            term = (scale * weight) * vector
            total = term if total is None else total + term
    return total
