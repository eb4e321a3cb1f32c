"""The integration methods by name: what the FMUs' ``method`` parameter selects."""

from __future__ import annotations

from .steppers import ExplicitEuler, ImplicitStepper, LinearizedImplicitEuler, NewtonImplicitEuler, Stepper, SymplecticEuler
from .stiff_steppers import BDF2, SDIRK2, Trapezoidal

STEPPERS = {cls.name: cls for cls in (LinearizedImplicitEuler, ExplicitEuler, SymplecticEuler, NewtonImplicitEuler,
                                      BDF2, SDIRK2, Trapezoidal)}
DEFAULT_METHOD = LinearizedImplicitEuler.name
#: Methods with an embedded error estimate (``step_with_error``): the ones that can step adaptively.
ADAPTIVE_METHODS = tuple(name for name, cls in STEPPERS.items() if hasattr(cls, "step_with_error"))


def make_stepper(name: str, *, solver=None) -> Stepper:
    """Return the stepper called ``name``; the error lists the valid names."""
    try:
        cls = STEPPERS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown method {name!r}; valid methods: {', '.join(STEPPERS)}") from None
    if issubclass(cls, ImplicitStepper):  # it solves linear systems
        return cls(solver)
    return cls()
