"""stiffspring's numerical library: implicit integration of stiff mass-spring systems.

Implements David Baraff's linearized implicit Euler (SIGGRAPH 2001 course
notes) for first-order systems ``X' = f(X)`` and, in Baraff-Witkin's velocity
form, for mass-spring systems ``M x'' = f(x, v)``, as the one-stage member of
a family of linearly implicit methods over one core
(:mod:`integrator.methods.core`): Rosenbrock tableaus (trapezoidal,
SDIRK2, RODAS4), BDF2, extrapolated linearly implicit Euler of orders 1-8,
a Newton-solved implicit Euler, with explicit and symplectic Euler to
compare against, adaptive step-size (and order) control, and one plan of
how an interval is advanced (:mod:`integrator.stepping.plan`). Knows nothing
of FMI.

Layers, each importing only those below it: ``kernels`` (compiled loops, with
their loader ``compiled``); ``model`` (scenes, state, forces, the system) and
``linalg`` (factorizations and which one a structure gets); ``methods`` (the
linearly implicit core, the methods as coefficients over it, step-size
control); ``stepping`` (plan, execute, closed forms, the compiled interval).

All internal imports are relative, so the package also works when the FMU
build bundles it under another name.
"""

from .errors import IntegratorError, SceneError, StepFailure
from .linalg import AutoSolver, ConjugateGradient, DirectSolver, LinearSolveResult
from .model.builders import SceneSetup, load_scene, particle_on_line_scene
from .model.first_order import Decay, ParticleOnLineFirstOrder
from .model.particle import ParticleOnLineSecondOrder
from .model.scene import PenaltyLines, Scene, Springs
from .model.state import SecondOrderState
from .model.system import MassSpringSystem
from .methods.control import ErrorNorm, PIController, StepProposal
from .stepping.execute import DEFAULT_MAX_WORK, AdvanceResult, Advancer, SolvePath, advance, execute, simulate, substep_count
from .stepping.plan import Plan, plan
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
    "AdvanceResult", "Advancer", "DEFAULT_MAX_WORK", "advance", "execute", "simulate", "substep_count",
    "ErrorNorm", "PIController", "StepProposal",
    "IntegratorError", "StepFailure",
    "Decay", "ParticleOnLineFirstOrder", "ParticleOnLineSecondOrder",
    "AutoSolver", "ConjugateGradient", "DirectSolver", "LinearSolveResult", "Plan", "SolvePath", "plan",
    "SceneError", "SceneSetup", "load_scene",
    "MassSpringSystem", "PenaltyLines", "Scene", "SecondOrderState", "Springs", "particle_on_line_scene",
    "ADAPTIVE_METHODS", "BDF2", "DEFAULT_METHOD", "METHODS", "SDIRK2", "Dopri5", "ExplicitEuler", "ExtrapolatedEuler",
    "LinearizedImplicitEuler", "Method", "NewtonImplicitEuler", "Rodas4", "StepResult", "StepStats",
    "SymplecticEuler", "Trapezoidal", "make_method",
]
