"""What a step is judged by: the scaled error, the PI controller's verdict, the finiteness of a state.

The compiled twin of :mod:`integrator.methods.control` (``ErrorNorm``, ``PIController``), decision for
decision; every adaptive step of the method kernels is judged by these.
"""

import math

#: Safety factor and the bounds of the step change per step (integrator.methods.control's).
STEP_SAFETY, STEP_GROWTH_MAX, STEP_SHRINK_MAX = 0.9, 5.0, 0.2
#: The PI controller's exponents, times ``1 / (error_order + 1)`` (PIController.BETA1, BETA2).
BETA1, BETA2 = 0.7, 0.4
#: The smallest error an accepted step remembers (an exact step must not zero the integral term).
ERROR_FLOOR = 1e-10


def scaled_error(error, y0, y1, tolerance):
    """``max |e| / (tol (1 + max(|y0|, |y1|)))``, inf when not finite (:class:`integrator.methods.control.ErrorNorm`).

    Parameters
    ----------
    error, y0, y1 : ndarray, shape (2 ndof,)
    tolerance : float
    """
    value = 0.0
    for k in range(error.shape[0]):
        scale = tolerance * (1.0 + max(abs(y0[k]), abs(y1[k])))
        value = max(value, abs(error[k]) / scale)
        if not math.isfinite(y1[k]):
            return math.inf
    return value if math.isfinite(value) else math.inf


def pi_decision(err, trial, memory, after_rejection, error_order):
    """:class:`integrator.methods.control.PIController`'s verdict on a step of scaled error ``err``.

    Returns
    -------
    accept : bool
    proposed : float
        The next step.
    memory : float
        The error the next verdict remembers (unchanged by a rejection).
    """
    exponent = 1.0 / (error_order + 1)
    if err <= 1.0:
        if err == 0.0:
            growth = STEP_GROWTH_MAX
        elif memory > 0.0 and not after_rejection:
            growth = STEP_SAFETY * err ** (-BETA1 * exponent) * memory ** (BETA2 * exponent)
        else:
            growth = STEP_SAFETY * err ** -exponent
        growth = min(STEP_GROWTH_MAX, max(STEP_SHRINK_MAX, growth))
        if after_rejection:
            growth = min(growth, 1.0)
        return True, trial * growth, max(err, ERROR_FLOOR)
    shrink = STEP_SHRINK_MAX if not math.isfinite(err) else max(STEP_SHRINK_MAX, STEP_SAFETY * err ** -exponent)
    return False, trial * shrink, memory


def finite(y):
    """Whether every entry of ``y`` (shape (m,)) is finite."""
    for k in range(y.shape[0]):
        if not math.isfinite(y[k]):
            return False
    return True
