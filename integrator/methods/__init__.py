"""The integration methods by name (the FMUs' ``method`` parameter): the registry.

Every method is a small class in its own module of this package, stating its
order, error order, stability and capabilities (see :mod:`.base` for the
contract); the implicit ones are coefficients over the one linearly implicit
core (:mod:`integrator.methods.core`). Adding a method is its module and
one line here.
"""

from __future__ import annotations

from .base import Method, StepResult, StepStats
from .bdf2 import BDF2
from .dopri5 import Dopri5
from .esdirk import Esdirk4
from .explicit import ExplicitEuler, SymplecticEuler
from .extrapolation import ExtrapolatedEuler
from .implicit_euler import LinearizedImplicitEuler
from .newton import NewtonImplicitEuler
from .rodas4 import Rodas4
from .sdirk2 import SDIRK2
from .trapezoidal import Trapezoidal

#: Method name -> class, in the order the FMUs list them.
METHODS = {cls.name: cls for cls in (LinearizedImplicitEuler, ExplicitEuler, SymplecticEuler, NewtonImplicitEuler,
                                     BDF2, SDIRK2, Trapezoidal, ExtrapolatedEuler, Rodas4, Dopri5, Esdirk4)}
DEFAULT_METHOD = LinearizedImplicitEuler.name
#: Methods with an embedded error estimate: the ones that can step adaptively (``tolerance > 0``).
ADAPTIVE_METHODS = tuple(name for name, cls in METHODS.items() if cls().adaptive)


def make_method(name: str) -> Method:
    """Return the method called ``name``; the error lists the valid names."""
    try:
        cls = METHODS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown method {name!r}; valid methods: {', '.join(METHODS)}") from None
    return cls()


__all__ = ["ADAPTIVE_METHODS", "BDF2", "DEFAULT_METHOD", "METHODS", "Dopri5", "Esdirk4", "ExplicitEuler", "ExtrapolatedEuler",
           "LinearizedImplicitEuler", "Method", "NewtonImplicitEuler", "Rodas4", "SDIRK2", "StepResult",
           "StepStats", "SymplecticEuler", "Trapezoidal", "make_method"]
