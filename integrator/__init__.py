"""stiffspring's numerical library: implicit integration of stiff mass-spring systems.

Implements David Baraff's linearized implicit Euler (SIGGRAPH 2001 course
notes) for first-order systems ``X' = f(X)`` and, in Baraff-Witkin's velocity
form, for mass-spring systems ``M x'' = f(x, v)``, as the one-stage member of
a family of linearly implicit methods over one core
(:mod:`integrator.linear_implicit`): Rosenbrock tableaus (trapezoidal,
SDIRK2, RODAS4), BDF2, extrapolated linearly implicit Euler of orders 1-8,
a Newton-solved implicit Euler, with explicit and symplectic Euler to
compare against, adaptive step-size (and order) control, and one planner
for the solve path (:mod:`integrator.planner`). Knows nothing of FMI.

All internal imports are relative, so the package also works when the FMU
build bundles it under another name.
"""

from .advance import DEFAULT_MAX_WORK, AdvanceResult, advance, simulate, substep_count
from .control import ErrorNorm, PIController, StepProposal
from .errors import IntegratorError, SceneError, StepFailure
from .first_order import Decay, ParticleOnLineFirstOrder
from .particle import ParticleOnLineSecondOrder
from .linear_algebra import LinearSolveResult
from .planner import AutoSolver, ConjugateGradient, DirectSolver, SolvePath, plan
from .scene import PenaltyLines, Scene, Springs
from .scenes import SceneSetup, load_scene, particle_on_line_scene
from .state import SecondOrderState
from .system import MassSpringSystem
from .methods import (
    ADAPTIVE_METHODS,
    BDF2,
    DEFAULT_METHOD,
    METHODS,
    Dopri5,
    SDIRK2,
    ExplicitEuler,
    ExtrapolatedEuler,
    LinearizedImplicitEuler,
    Method,
    NewtonImplicitEuler,
    Rodas4,
    StepResult,
    StepStats,
    SymplecticEuler,
    Trapezoidal,
    make_method,
)

__all__ = [
    "AdvanceResult", "DEFAULT_MAX_WORK", "advance", "simulate", "substep_count",
    "ErrorNorm", "PIController", "StepProposal",
    "IntegratorError", "StepFailure",
    "Decay", "ParticleOnLineFirstOrder", "ParticleOnLineSecondOrder",
    "AutoSolver", "ConjugateGradient", "DirectSolver", "LinearSolveResult", "SolvePath", "plan",
    "SceneError", "SceneSetup", "load_scene",
    "MassSpringSystem", "PenaltyLines", "Scene", "SecondOrderState", "Springs", "particle_on_line_scene",
    "ADAPTIVE_METHODS", "BDF2", "DEFAULT_METHOD", "METHODS", "SDIRK2", "Dopri5", "ExplicitEuler", "ExtrapolatedEuler",
    "LinearizedImplicitEuler", "Method", "NewtonImplicitEuler", "Rodas4", "StepResult", "StepStats",
    "SymplecticEuler", "Trapezoidal", "make_method",
]
