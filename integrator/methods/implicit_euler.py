"""Baraff's linearized implicit Euler: the one-stage member of the Rosenbrock family, and the default method."""

from __future__ import annotations

from .core import newton_iteration
from .rosenbrock import RosenbrockMethod, RosenbrockTableau
from ..model.state import SecondOrderState

#: One stage with gamma = 1: ``(I - h J) U_1 = h f(y0)``, ``y1 = y0 + U_1``. The
#: second stage, ``(I - h J) U_2 = h f(y1)``, feeds only the error estimate
#: ``(U_2 - U_1) / 2 = (I - h J)^-1 h/2 (f(y1) - f(y0))``: the leading term
#: ``h^2/2 y''`` of the local error, already filtered by the solve.
IMPLICIT_EULER = RosenbrockTableau(gamma=1.0, a=((), (1.0,)), c=((), (0.0,)), m=(1.0,), e=(-0.5, 0.5))


class LinearizedImplicitEuler(RosenbrockMethod):
    """Linearized implicit Euler (the slides' method; Baraff-Witkin's velocity form for second order).

    First order: ``(I - h df/dX) dX = h f(X0)``, ``X1 = X0 + dX``. Second
    order, through the core's elimination:
    ``(M - h df/dv - h^2 df/dx) dv = h (f0 + h df/dx v0)``, ``v1 = v0 + dv``,
    ``x1 = x0 + h v1``. Order 1; exact implicit Euler on linear problems,
    A- and L-stable there (``x' = -k x`` gives ``x0 / (1 + h k)`` at any
    ``h``); one linear solve per step, two with the error estimate.
    """

    name = "implicit_euler"
    tableau = IMPLICIT_EULER
    order = 1
    error_order = 1
    l_stable = True
    stability = "unconditionally stable (A- and L-stable on linear problems)"
    corrects_refused_steps = True

    def corrected(self, dynamics, state, refused, h: float, solver):
        """A refused step (``state`` to ``refused``, of ``h``) corrected by one Newton iteration of implicit
        Euler's equations, linearized where it ended: ``(state, StepStats)``.

        Where the guard refuses a linearized step, the linear model at its start missed the springs'
        rotation over it; the model at its end has them. On a falling cloth (``cloth:100``, h = 1/60 s,
        the three steps after the first from flat) the corrected steps lost 3-9% of the energy they
        moved where the linearized ones created 7-79%, at one more solve where halves take two or
        more (docs/methods.md). Its solve is a
        correction's (:class:`~integrator.linalg.factorizations.CorrectionTolerance`).
        Second-order scenes only (``dynamics.order == 2``).
        """
        dx, dv, _, linearization = newton_iteration(dynamics, state, refused.x - state.x, refused.v - state.v,
                                                      h, solver, correction=True)
        return SecondOrderState(state.x + dx, state.v + dv), linearization.stats()
