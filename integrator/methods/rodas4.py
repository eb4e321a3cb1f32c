"""RODAS4 (Hairer and Wanner): a six-stage, stiffly accurate, L-stable Rosenbrock method of order 4(3)."""

from __future__ import annotations

from .rosenbrock import RosenbrockMethod, RosenbrockTableau

_A5 = (1.221224509226641, 6.019134481288629, 12.53708332932087, -0.6878860361058950)

#: The coefficients of Hairer's ``rodas.f`` (method 1, "RODAS4"), transformed
#: form. Stiffly accurate: the last two stages' points are the embedded
#: (order 3) and the final (order 4) solution, so the estimate is ``U_6``.
RODAS4_TABLEAU = RosenbrockTableau(
    gamma=0.25,
    a=((),
       (1.544,),
       (0.9466785280815826, 0.2557011698983284),
       (3.314825187068521, 2.896124015972201, 0.9986419139977817),
       _A5,
       (*_A5, 1.0)),
    c=((),
       (-5.6688,),
       (-2.430093356833875, -0.2063599157091915),
       (-0.1073529058151375, -9.594562251023355, -20.47028614809616),
       (7.496443313967647, -10.24680431464352, -33.99990352819905, 11.70890893206160),
       (8.083246795921522, -7.981132988064893, -31.52159432874371, 16.31930543123136, -6.058818238834054)),
    m=(*_A5, 1.0, 1.0),
    e=(0.0, 0.0, 0.0, 0.0, 0.0, 1.0),
    # the estimate is the last stage, computed for the solution anyway: fixed steps are guarded for free
    guards_fixed_steps=True,
)


class Rodas4(RosenbrockMethod):
    """RODAS4: order 4 with an embedded order-3 estimate, L-stable and stiffly accurate.

    Six solves with one matrix and five force evaluations per step (the
    Jacobian once). Its order holds with the exact Jacobian only (a
    Rosenbrock method, not a W-method), and its stability is linear
    stability: a fixed step far too long for a strongly nonlinear scene is
    unstable (the falling cloth at h = 1/60 reached velocities of 1e4-1e13
    m/s in one step), so fixed steps are guarded by the free estimate and
    split while it exceeds the state's scale.
    """

    name = "rosenbrock"
    tableau = RODAS4_TABLEAU
    order = 4
    error_order = 3
    l_stable = True
    stability = "L-stable and stiffly accurate (A-stable, R(z) -> 0 as z -> -inf)"
