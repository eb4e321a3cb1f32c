"""stiffspring's numerical library: implicit integration of stiff mass-spring systems.

Implements David Baraff's linearized implicit Euler (SIGGRAPH 2001 course
notes) for first-order systems ``X' = f(X)`` and, in Baraff-Witkin's velocity
form, for mass-spring systems ``M x'' = f(x, v)``; with explicit and
symplectic Euler to compare against, a Newton-solved implicit Euler for
nonlinear springs, second-order stiff methods (trapezoidal, SDIRK2, BDF2)
and adaptive step-size control. Knows nothing of FMI.

All internal imports are relative, so the package also works when the FMU
build bundles it under another name.
"""

from .advance import AdvanceResult, advance, simulate, substep_count
from .errors import IntegratorError, StepFailure
from .first_order import Decay, ParticleOnLineFirstOrder
from .linear_solvers import AutoSolver, ConjugateGradient, DirectSolver, LinearSolveResult
from .scenes import SceneError, SceneSetup, load_scene
from .mass_spring import (
    MassSpringSystem,
    PenaltyLines,
    Scene,
    SecondOrderState,
    Springs,
    particle_on_line_scene,
)
from .steppers import ExplicitEuler, LinearizedImplicitEuler, NewtonImplicitEuler, Stepper, SymplecticEuler
from .stiff_steppers import BDF2, SDIRK2, Trapezoidal
from .methods import ADAPTIVE_METHODS, DEFAULT_METHOD, STEPPERS, make_stepper

__all__ = [
    "AdvanceResult", "advance", "simulate", "substep_count",
    "IntegratorError", "StepFailure",
    "Decay", "ParticleOnLineFirstOrder",
    "AutoSolver", "ConjugateGradient", "DirectSolver", "LinearSolveResult",
    "SceneError", "SceneSetup", "load_scene",
    "MassSpringSystem", "PenaltyLines", "Scene", "SecondOrderState", "Springs", "particle_on_line_scene",
    "ADAPTIVE_METHODS", "BDF2", "SDIRK2", "Trapezoidal",
    "DEFAULT_METHOD", "STEPPERS", "ExplicitEuler", "LinearizedImplicitEuler", "NewtonImplicitEuler",
    "Stepper", "SymplecticEuler", "make_stepper",
]
