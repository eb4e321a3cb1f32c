"""The integration methods by name: what the FMUs' ``method`` parameter selects."""

from __future__ import annotations

from .steppers import ExplicitEuler, LinearizedImplicitEuler, NewtonImplicitEuler, Stepper, SymplecticEuler
from .stiff_steppers import BDF2, SDIRK2, Trapezoidal

STEPPERS = {cls.name: cls for cls in (LinearizedImplicitEuler, ExplicitEuler, SymplecticEuler, NewtonImplicitEuler,
                                      BDF2, SDIRK2, Trapezoidal)}
DEFAULT_METHOD = LinearizedImplicitEuler.name
#: Methods with an embedded error estimate (``step_with_error``): the ones that can step adaptively.
ADAPTIVE_METHODS = tuple(name for name, cls in STEPPERS.items() if hasattr(cls, "step_with_error"))
#: Methods that solve linear systems (and so take a ``solver``).
_IMPLICIT = (LinearizedImplicitEuler, NewtonImplicitEuler, BDF2, SDIRK2, Trapezoidal)


def make_stepper(name: str, *, solver=None) -> Stepper:
    """Return the stepper called ``name``; the error lists the valid names."""
    try:
        cls = STEPPERS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown method {name!r}; valid methods: {', '.join(STEPPERS)}") from None
    if cls in _IMPLICIT:
        return cls(solver)
    return cls()
