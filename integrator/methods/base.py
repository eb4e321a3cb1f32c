"""What an integration method is: the contract, the step result, and the linear-map helpers.

Contract of a method (what a subclass states and implements):

1. Class attributes: ``name`` (the FMUs' ``method`` value), ``order`` (global
   order of accuracy), ``error_order`` (order of the companion solution its
   embedded error estimate compares with; ``None``: no estimate, so it cannot
   step adaptively), ``stability`` (one line), ``a_stable`` and ``l_stable``,
   ``explicit`` (no linear solve), ``history`` (a step needs the previous
   step of the same interval through ``memory``: multistep methods),
   ``systems`` (the system orders it integrates: 1 for ``X' = f(X)``, 2 for
   ``M x'' = f(x, v)``).
2. ``step(dynamics, state, h, memory=None, *, solver=None, error_norm=None)
   -> StepResult``. It never modifies ``state``; a failure raises
   :class:`~integrator.errors.StepFailure`. ``memory`` is what the previous
   step returned (``None`` at an interval's start); ``solver`` the
   linear setup of a plan, or a bare policy (:mod:`integrator.linalg`); with an ``error_norm``
   (adaptive stepping) the result's ``error`` is the scaled error norm of its
   embedded estimate (at most 1: acceptable).
3. One-step methods whose effect on a linear problem is known give
   ``linear_increment(h, A)``: on ``y' = A y + w`` (``A`` constant, shape
   ``(d, d)``) one step is ``y1 = y0 + linear_increment(h, A) @ (A y0 + w)``.
   The closed form and the stability function are derived from it
   (``linear_map_available`` says whether it exists).
4. ``stable_step_limit(order, rate, damping_ratio)``: the largest stable step
   on the linear test problem (``inf`` for unconditionally stable methods).
5. ``controller``: the step-size controller of an adaptive method
   (:class:`~integrator.methods.control.PIController` from ``error_order`` unless the
   method brings its own).
6. Methods with ``compiled = True`` give ``compiled_interval(kernels, scene,
   layout)``, a function ``run(y, steps, h, drag) -> (status, steps done,
   rejected, at rest)`` advancing ``y`` in place by the same steps as ``step``,
   a whole interval in one call of :mod:`integrator.kernels` (tested against
   ``step``), made once per scene (:class:`integrator.compiled.PreparedCall`). Adaptive ones name their ``kernel_family`` and
   give ``kernel_coefficients(kernels)``, the named tuple of that family
   (:mod:`integrator.kernels.data`); ``run_compiled_adaptive(...) -> (status,
   accepted, rejected, proposal)`` then runs the kernels' one adaptive driver.

Methods are configuration (they hold no state between steps: what a step
passes on travels in ``memory``), compare equal when their type and
parameters are equal, and can be cache keys.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from .control import PIController, StepProposal
from ..errors import StepFailure


#: A failed fixed step of an implicit method is split in halves at most this many times over (2^10
#: pieces): by the executor on the numpy path (integrator.stepping.execute), inside the kernels compiled.
MAX_HALVINGS = 10


class StepStats(NamedTuple):
    """Work done by one step, and what its last linear solve met.

    ``rejected`` counts pieces of the step the method redid smaller on its
    own (the extrapolated Euler splits a macro step that diverges);
    ``at_rest``: the last solve had a zero right-hand side (nothing to solve);
    ``fell_back``: its CG did not converge and SuperLU finished it.
    """

    linear_iterations: int = 0
    newton_iterations: int = 0
    rejected: int = 0
    at_rest: bool = False
    fell_back: bool = False


class StepResult(NamedTuple):
    """What :meth:`Method.step` returns.

    ``error`` is the scaled error norm when an ``error_norm`` was given
    (``None`` otherwise); ``memory`` is what the next step of the same
    interval needs (``None``: nothing).
    """

    state: object
    stats: StepStats
    error: float | None = None
    memory: object = None


class Method:
    """Base class of the integration methods; see the module docstring for the contract."""

    name: str = ""
    order: int = 0
    error_order: int | None = None
    stability: str = ""
    a_stable: bool = True
    l_stable: bool = False
    explicit: bool = False
    history: bool = False
    systems: tuple[int, ...] = (1, 2)
    linear_map_available: bool = True
    #: whether the method has a compiled form for mass-spring scenes (``compiled_interval``)
    compiled: bool = False
    #: whether a step is computed with the Jacobian at its start only (its stages solve linear systems,
    #: not the nonlinear equations): its result is then checked against that linear model's validity
    linearized: bool = False
    #: whether a fixed step the guard refuses is corrected first (:meth:`corrected`: one Newton iteration of the
    #: method's own implicit equations from where it ended), and redone in halves only if that is refused too
    corrects_refused_steps: bool = False
    #: an adaptive compiled method's family: the argument of the kernels' adaptive driver
    #: (``"rosenbrock"``, ``"butcher"`` or ``"extrapolation"``) its ``kernel_coefficients`` go to
    kernel_family: str | None = None
    #: what a step costs against one of linearized implicit Euler on the same scene and path, for the
    #: work limit (:func:`integrator.stepping.execute.work_per_substep`): the linear solves it takes.
    #: Measured (``chain:1000``, compiled, benchmarks/work_units.py): RODAS4 2.4-5.2, SDIRK2 1.4-2.2,
    #: the extrapolation of order 2 1.5, ESDIRK4 5-13, the others at most 1.
    work_factor: float = 1.0

    @property
    def adaptive_work_factor(self) -> float:
        """:attr:`work_factor` for a trial of adaptive stepping (the same, unless the adaptive mode solves more)."""
        return self.work_factor

    # -- the contract ----------------------------------------------------------
    def step(self, dynamics, state, h: float, memory=None, *, solver=None, error_norm=None) -> StepResult:
        raise NotImplementedError  # pragma: no cover - abstract

    def linear_increment(self, h: float, A: np.ndarray) -> np.ndarray:
        raise NotImplementedError  # pragma: no cover - abstract

    def stable_step_limit(self, order: int, rate: float, damping_ratio: float = 0.0) -> float:
        return math.inf

    @property
    def adaptive(self) -> bool:
        """Whether the method has an embedded error estimate, and so can step adaptively."""
        return self.error_order is not None

    @property
    def controller(self):
        return PIController(self.error_order)

    def compiled_coefficients(self, kernels):
        """:meth:`kernel_coefficients`, built once per method: the kernels' drivers find their compiled
        code by the identity of what they are given (:class:`integrator.compiled.RepeatedCall`)."""
        found = self.__dict__.get("_compiled_coefficients")
        if found is None or found[0] is not kernels:
            found = self._compiled_coefficients = (kernels, self.kernel_coefficients(kernels))
        return found[1]

    def run_compiled_adaptive(self, kernels, y, H, h_max, first_step, proposal, tolerance, drag, scene, layout,
                              min_step_fraction, max_trials):
        """An adaptive interval in one call of the kernels' adaptive driver, ``y`` advanced in place.

        (The numbers are cast to the types the driver is compiled for: an integer
        ``H`` would compile another copy of it.)
        """
        control = kernels.AdaptiveControl(interval=float(H), h_max=float(h_max), first_step=float(first_step),
                                          error=float(proposal.error), order=int(proposal.order),
                                          tolerance=float(tolerance), min_step_fraction=float(min_step_fraction),
                                          max_trials=int(max_trials))
        status, accepted, rejected, step, error, order = kernels.adaptive_interval(
            y, control, drag, scene, layout, **{self.kernel_family: self.compiled_coefficients(kernels)})
        return status, accepted, rejected, StepProposal(step, order, error)

    # -- derived -------------------------------------------------------------------
    def stability_function(self, z: complex) -> complex:
        """``R(z)`` of one step on ``y' = lambda y``, ``z = h lambda``: derived from :meth:`linear_increment`."""
        A = np.array([[z]], dtype=complex)
        return complex(1.0 + self.linear_increment(1.0, A)[0, 0] * z)

    def check_system(self, dynamics) -> None:
        if dynamics.order not in self.systems:
            kind = "second-order systems (order = 2)" if self.systems == (2,) else "first-order systems (order = 1)"
            raise StepFailure(f"method {self.name!r} is only defined for {kind}.")

    # -- configuration semantics -----------------------------------------------------
    def parameters(self) -> tuple:
        """The configuration that distinguishes two instances (none by default)."""
        return ()

    @property
    def identity(self):
        """Plain data naming this method and its configuration, for keys that must be serialised.

        The name alone for the default configuration (every FMU's method), else
        ``(name, *parameters)``: two methods have the same identity exactly when
        they compare equal, and no registry is needed to compare one.
        """
        parameters = self.parameters()
        return self.name if parameters == type(self)().parameters() else (self.name, *parameters)

    def __eq__(self, other) -> bool:
        return type(self) is type(other) and self.parameters() == other.parameters()

    def __hash__(self) -> int:
        return hash((type(self).__name__, self.parameters()))

    def __repr__(self) -> str:
        return f"{type(self).__name__}({', '.join(map(repr, self.parameters()))})"


def free_acceleration(dynamics, f: np.ndarray) -> np.ndarray:
    """``M^-1 f`` with zero acceleration on pinned dofs."""
    acceleration = np.zeros_like(f)
    free = dynamics.free_dofs
    acceleration[free] = f[free] / dynamics.mass_per_dof[free]
    return acceleration
