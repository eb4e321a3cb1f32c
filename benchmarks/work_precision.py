"""Work-precision: run time against error for every method of ours, for SUNDIALS CVODE and scipy, and for CVODE on a compiled right-hand side.

Scenes (``--scenes`` picks some by key or name): ``decay`` (``x' = -k x``,
k = 1e4), ``particle1`` (the particle-on-line in first-order form, k = 1e6),
``particle2`` (the particle as a mass on the penalty line, second order,
k = 1e6, damping ratio 0.1, over about 8 periods), each with its analytic
solution; ``chain:50``, ``chain:500`` and ``cloth:10`` (0.5 s, 20 outputs,
dragged at the handle by (1, 0, 0) N) against scipy Radau at rtol = atol =
1e-12 with the analytic Jacobian, checked against DOP853 at 1e-12 (the
discrepancy is in the JSON; chain:500's reference takes about 12 s, which is
why it runs over the same 0.5 s as chain:50). ``--quick`` runs chain:10 and
cloth:4 over 0.1 s instead. Errors are the maximum over the output grid (and
at the final time, in the JSON), of the whole state for first-order scenes
and of the positions for second-order ones.

Issue 22's stiff scenes, where the stiffness should be skipped (defined in
``benchmarks/stiff_scenes.py``), observed every 0.05 s (a co-simulation's
communication step) with the error on the handle's position, the observable
a co-simulation uses: ``hanging_chain`` (20 particles, 1 kg, k = 1e6 N/m,
damping 1 N s/m along the springs, pinned at the top and hanging at rest in
static equilibrium, dragged sideways at its free end by (1, 0, 0) N for 2 s:
a swing of about 0.9 m, strains below 1.1e-4), ``stiff_particle`` (the
particle on the line, k = 1e6, m = 1 kg, c = 1 N s/m, from rest on the line,
dragged along it by 1 N with 0.1 N across it, 2 s, analytic solution) and
``stiff_cloth`` (cloth:8, k = 1e5, damping 1 N s/m along the springs,
falling from flat and dragged at its handle corner, 0.5 s); ``--quick``:
0.2, 0.2 and 0.1 s. Their reference is scipy DOP853 at rtol = atol = 1e-12
(Radau at that tolerance takes minutes on them), checked against compiled
CVODE BDF at 1e-12 (the discrepancy is in the JSON and the printed header).

Issue 25's ``large_cloth``, run only when named (``--scenes large_cloth``,
27 minutes at ``--budget 20``, 12 at 10; see ``OPTIONAL_SCENES``): ``cloth:100``
(10^4 particles, 6e4 states, 59 002 springs) at the MassSpring FMU's defaults
(k = 1e3 N/m, bend springs 1e2, undamped), falling from flat and dragged at
its handle by (1, 0, 0) N for 0.2 s, observed every 0.05 s on the handle's
position like the stiff scenes (``--quick``: cloth:20, 0.1 s). The default
stiffness, not a stiffer one: with particles of 1e-4 kg it already puts the
fastest mode near 1e4 rad/s, an explicit step of at most about 2e-4 s, 250 of
them per communication step, which is the question at this size; it is also
what the FMU runs. Reference: scipy DOP853 at rtol = atol = 1e-10 on the
compiled right-hand side (at 1e-12 on the library's numpy one it took 14
min), checked against our compiled dopri5 adaptive at 1e-9. Contestants: ours
only, each on the plan's path (the explicit methods compiled; the implicit ones
on CG with multigrid, which has no kernel), ``LARGE_CLOTH_METHODS`` at fixed
steps ``h = 0.05 / m`` (``LARGE_CLOTH_SUBSTEPS``, from the communication step
to past the explicit bounds) and dopri5 adaptive, with ``max_work`` raised
(``LARGE_CLOTH_MAX_WORK``); no /numpy reruns and no peers: CVODE's interleaved
band (lband 1205, uband 1199) makes each band LU of its 6e4 unknowns about
1.7e11 flops after 2 405 right-hand sides of difference quotients, and its
analytic-Jacobian variant needs a dense 6e4 x 6e4 buffer (29 GB); scipy's
LSODA factors densely; Radau and BDF (SuperLU on 6e4 unknowns) were not
tried; scipy DOP853, explicit, is the reference.
Goal (d) is therefore not measured there, (c) is.

Contestants, all on the same forces-only right-hand side
(``dynamics.rhs``, ``dynamics.first_order_rhs``) and, where they take one,
the library's analytic Jacobian (``dynamics.first_order_jacobian``):

* ours (family "ours"), through :func:`integrator.advance` per output
  interval with :class:`integrator.AutoSolver`: every method of
  ``lib.METHODS`` and ``extrapolated_euler/order4``, ``/order6`` at a sweep
  of fixed steps ``h = T / n`` (on the scenes with a closed form also
  ``<method>/stepwise``, forced substep by substep), and every adaptive method
  (``<method>/adaptive``) at a sweep of tolerances, carrying
  ``result.proposal`` from interval to interval;
* Python-side peers (family "peer") at rtol = atol = 1e-2 .. 1e-10:
  CVODE (scikit-sundae) ``cvode BDF band`` and ``cvode Adams band`` with
  CVODE's own difference-quotient band Jacobian, ``cvode BDF dense`` with the
  analytic Jacobian (only up to :data:`DENSE_MAX_STATES` states); scipy
  ``solve_ivp`` Radau and BDF (analytic sparse Jacobian), LSODA (analytic,
  dense: it takes no sparse one) and DOP853 (explicit). CVODE sees the state
  interleaved per particle, ``[x_p, v_p]``, so that the band stays narrow
  (chain: lband 11, uband 5, computed from the permuted Jacobian's sparsity
  at a random state). Which Jacobian each CVODE variant gets was measured
  (median of 3, chain:50 and chain:500, rtol 1e-2 .. 1e-8): with the band
  solver CVODE's difference quotients (lband + uband + 1 right-hand sides)
  beat the analytic Jacobian, which costs about as much in Python and must be
  scattered into the N x N buffer scikit-sundae hands ``jacfn`` (BDF, chain:50
  at 1e-2: 9.9 against 17.6 ms; chain:500 at 1e-6: 319 against 333 ms; Adams
  alike); with the dense solver the difference quotients cost N right-hand
  sides and the analytic Jacobian wins (chain:50 at 1e-6: 38 against 81 ms);
* compiled peers (family "compiled peer"), the strongest peer:
  ``compiled cvode BDF band`` and ``compiled cvode Adams band``, CVODE on a
  numba-compiled right-hand side of the scene written here (one loop over
  springs and penalty lines; for the first-order scenes ``X' = lam X + b``),
  with CVODE's difference-quotient band Jacobian, and
  ``compiled cvode BDF band, analytic J`` with a compiled banded analytic
  Jacobian, which helps where Jacobians are frequent and the N x N buffer
  small (chain:50 at 1e-8: 14 against 22 ms) and not on chain:500 (at 1e-6:
  213 against 191 ms; 72 MB of buffer, few Jacobians); the analytic Jacobian
  did not help Adams (chain:50 at 1e-6: 7.3 against 7.3 ms), so that variant
  is left out. The kernels are checked against the library's right-hand side
  and Jacobian to 1e-12 at start-up, and the run aborts otherwise.

Timing: single-threaded BLAS (set before numpy loads), one warm-up run, then
the median of ``--repeats`` runs, all in one process (a warm-up longer than
``--budget`` is the point's time by itself). A sweep goes coarse to fine and
stops once a run exceeds ``--budget`` seconds or the error is below 1e-10; a
run is abandoned after :data:`RUN_LIMIT_FACTOR` budgets (recorded as failed;
checked after every output, every peer's right-hand side and, through
:class:`DeadlineSolver`, every linear solve of ours on the numpy path).

Output: ``out/work_precision.json`` (every point), ``out/work_precision.png``
(log-log error against time, one panel per scene; ours solid, Python-side
peers dashed, compiled peers dotted, each family's contestants that are its
best at some error level) and printed tables: per contestant the time to
reach errors 1e-2, 1e-4, 1e-6 (log-log interpolation between its points,
from one at most 100x above the level: not from a blown-up run), and per
scene and level the best of each family with the ratios best Python-side
peer / best of ours and best compiled peer / best of ours (above 1: ours is
faster); then per scene and level the best implicit and the best explicit
method of ours (by the method's ``explicit`` declaration; on scenes with a
closed form from the ``/stepwise`` runs, since the closed form costs the
same at every step size) and the best compiled CVODE, with the ratios best
explicit / best implicit and best compiled CVODE / best implicit. Runs of
ours record the steps their method redid (``rejected_steps``); a run that
raises :class:`integrator.StepFailure` is a failed point, and its sweep
goes on to the next setting.

Goals (issues): on chain:50 and chain:500 (chain:10 in --quick), at 1e-2,
1e-4 and 1e-6, (a) the best of ours at least as fast as the best Python-side
peer (ratio >= 1); (b) the best of ours in at most half the time of the best
compiled peer (ratio >= 2). On the stiff scenes, issue 22's: (c) the best
implicit method of ours faster than the best explicit one (ratio > 1); (d)
the best implicit method of ours in at most a third of the best compiled
CVODE's time (ratio >= 3). Either is met where ours reaches a level the
other does not reach within its budget.

Usage: python benchmarks/work_precision.py [--quick] [--scenes KEY ...] [--repeats 3] [--budget 1.0] [--out-dir out]
       python benchmarks/work_precision.py --scenes large_cloth --budget 20   # issue 25's large cloth
       python benchmarks/work_precision.py --replot out/work_precision.json
"""

from __future__ import annotations

import os

for _variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")  # single-threaded BLAS: must precede the numpy import

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Callable, NamedTuple  # noqa: E402

import numpy as np  # noqa: E402
import scipy.sparse as sp  # noqa: E402
from scipy.integrate import solve_ivp  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import integrator as lib  # noqa: E402
from benchmarks.common import machine, write_json  # noqa: E402
from benchmarks.stiff_scenes import (DRAG, LARGE_CLOTH_WIDTH, handle_dofs, hanging_chain, large_cloth,  # noqa: E402
                                     stiff_cloth)

LEVELS = (1e-2, 1e-4, 1e-6)  # the error levels of the tables and goals
TOLERANCES = tuple(10.0 ** -e for e in range(2, 11))  # rtol = atol of the peers and of our adaptive runs
QUICK_TOLERANCES = (1e-2, 1e-4, 1e-6)
STEP_COUNTS = tuple(int(round(10 ** e)) for e in np.arange(1.0, 6.01, 0.5))  # our fixed steps: h = T / n
QUICK_STEP_COUNTS = tuple(int(round(10 ** e)) for e in np.arange(1.0, 3.01, 0.5))
EXTRAPOLATION_ORDERS = (4, 6)  # fixed orders of the extrapolated Euler, besides its default
SMALLEST_ERROR = 1e-10  # a sweep stops below this error
INTERPOLATION_SPAN = 100.0  # the time to reach a level interpolates from a point at most this far above it
ERROR_FLOOR = 1e-12  # the plot's lowest error
#: a run taking this many budgets is abandoned (checked per output, right-hand side or linear solve)
RUN_LIMIT_FACTOR = 10.0
CVODE_MAX_STEPS = 100_000  # CVODE's max_num_steps per output interval (the run limit usually stops it first)
DENSE_MAX_STATES = 600  # cvode BDF dense only up to this many states (an N^3 / 3 factorization per Jacobian)
REFERENCE_TOLERANCE = 1e-12  # rtol = atol of the numerical reference and its check
KERNEL_TOLERANCE = 1e-12  # compiled kernels must match the library to this, relative to the largest entry
PEER_GOAL, COMPILED_GOAL = 1.0, 2.0  # goals: best peer / best ours and best compiled peer / best ours
#: issue 22's goals on the stiff scenes: best explicit / best implicit of ours above this, and best
#: compiled CVODE / best implicit of ours at least this
EXPLICIT_GOAL, CVODE_GOAL = 1.0, 3.0
OBSERVATION_INTERVAL = 0.05  # s: the stiff scenes' output grid, a co-simulation's communication step
#: t_end of the stiff scenes, full and --quick
STIFF_SECONDS = {"hanging_chain": (2.0, 0.2), "stiff_particle": (2.0, 0.2), "stiff_cloth": (0.5, 0.1)}
#: the stiff particle: m = 1 kg on the penalty line (k = 1e6), lightly damped (c = 1 N s/m, a damping
#: ratio of 5e-4 on the line's mode), from rest on the line, dragged along it by 1 N with 0.1 N across
#: it, which excites the line's mode by 1e-7 m: a method that damps that mode away errs by no more
#: than that on it, below every error level
STIFF_PARTICLE = dict(k=1e6, m=1.0, c=1.0, y0=0.0, fx=1.0, fy=0.1)
FAMILIES = ("ours", "ours, numpy", "peer", "compiled peer")
#: issue 25's large cloth (``--scenes large_cloth``, not in the default run: 12 minutes at --budget 10, 27 at
#: --budget 20): the width of its cloth:W and its t_end, full and --quick
LARGE_CLOTH_WIDTHS = (LARGE_CLOTH_WIDTH, 20)
LARGE_CLOTH_SECONDS = (0.2, 0.1)
#: its contestants, all on the plan's path (no /numpy reruns): the default (implicit Euler, CG), the
#: higher-order implicit methods and the explicit ones. bdf2 and sdirk2 are left out: at the communication
#: step each took minutes (208 and 300 s over 0.2 s, 52 and 49 steps redone by the guards), against
#: 9-10 s for implicit Euler; the rest of lib.METHODS to keep the run under half an hour.
LARGE_CLOTH_METHODS = ("implicit_euler", "rosenbrock", "esdirk4", "symplectic_euler", "dopri5")
LARGE_CLOTH_ADAPTIVE = ("dopri5",)
#: its fixed steps, h = OBSERVATION_INTERVAL / m for these m (full, --quick): from the communication step
#: itself to past the explicit methods' stability bounds (about 2e-4 s), about 1.6x apart, denser than
#: STEP_COUNTS' half decades where the explicit methods' bound sits
LARGE_CLOTH_SUBSTEPS = ((1, 2, 3, 5, 8, 12, 20, 30, 50, 80, 120, 160, 200, 250, 300, 400, 500, 800, 1200, 2000,
                         3000, 5000, 8000), (1, 3, 10, 30, 60, 100, 200, 400))
#: its runs may do this much work per communication step (work units, see integrator.DEFAULT_MAX_WORK): the
#: default 1e7 refuses implicit Euler at h = 0.05 / 16 s (1.02e7) and RODAS4 and ESDIRK4 at 0.05 / 4 s, and
#: the benchmark asks what each setting costs, not whether the default allows it (every run the tables name
#: as the cheapest also runs at the default); a finite number: the adaptive path does not take inf
#: (int(max_work / trial_work) in integrator/stepping/execute.py)
LARGE_CLOTH_MAX_WORK = 1e15
#: its reference: scipy DOP853 on the compiled right-hand side at this rtol = atol (2.8 min on a busy machine;
#: 4.6 at 1e-12), checked against our compiled dopri5, adaptive at this tolerance (1.4 min; 5.5 at 1e-11):
#: 8.8e-12 m apart; against DOP853 at 1e-12 on the library's numpy right-hand side (14 min) 5.6e-12 and 3.4e-12 m
LARGE_REFERENCE_TOLERANCE, LARGE_CHECK_TOLERANCE = 1e-10, 1e-9


class Contest(NamedTuple):
    """Who runs on a scene and at which settings; the default: everyone, at the default sweeps."""

    methods: tuple[str, ...] | None = None   # fixed-step methods of ours (None: lib.METHODS and the extrapolations)
    adaptive: tuple[str, ...] | None = None  # adaptive methods of ours (None: lib.ADAPTIVE_METHODS)
    substeps: tuple[int, ...] | None = None  # fixed steps OBSERVATION_INTERVAL / m (None: t_end / STEP_COUNTS)
    numpy_path: bool = True                  # the /numpy reruns, where the scene steps compiled
    peers: bool = True                       # CVODE and scipy (Python-side and compiled)
    max_work: float = lib.DEFAULT_MAX_WORK   # our runs' max_work per output interval

    def describe(self) -> dict:
        return dict(self._asdict(), max_work=float(self.max_work))


class RunLimit(Exception):
    """A run exceeded :data:`RUN_LIMIT_FACTOR` budgets and was abandoned."""


class Deadline:
    """The wall-clock time the current run must end by (set before each run)."""

    at = math.inf

    @classmethod
    def check(cls) -> None:
        if time.perf_counter() > cls.at:
            raise RunLimit(f"abandoned after {RUN_LIMIT_FACTOR:g} budgets")


class DeadlineSolver(lib.AutoSolver):
    """The default policy, checking :class:`Deadline` after every linear solve on the numpy path.

    One output interval can outlast the run limit many times: RODAS4 at the communication step on the
    large cloth took 18 minutes over 0.2 s (96 steps redone). The compiled paths own whole intervals and
    call no Python; their intervals are short on every scene here.
    """

    def remember(self, result) -> None:
        super().remember(result)
        Deadline.check()


@dataclass
class Problem:
    """A scene: dynamics + state for us, a first-order ODE for the peers, and what the errors are measured against.

    ``order`` interleaves the first-order state per particle for CVODE
    (``interleaved = flat[order]``, ``flat = interleaved[back]``).
    """

    name: str
    dynamics: object
    state: object
    t_end: float
    outputs: int
    closed_form: bool           # whether advance() has a closed-form path here
    exact: Callable | None = None
    ndof: int = 0               # positions measured (second order)
    observed: np.ndarray | None = None    # the flat state's entries measured instead (the handle's position)
    stiff: bool = False                   # one of issue 22's stiff scenes: its goals are measured here
    #: how a numerical reference is computed: "radau" (scipy Radau, checked by DOP853), "dop853"
    #: (scipy DOP853, checked by compiled CVODE BDF: Radau at 1e-12 takes minutes on the stiff scenes) or
    #: "large" (scipy DOP853 on the compiled right-hand side, checked by our dopri5: the large cloth)
    reference_by: str = "radau"
    contest: Contest = Contest()
    reference: np.ndarray | None = None   # shape (outputs + 1, measured)
    reference_check: float | None = None  # |reference - check| when the reference is numerical
    order: np.ndarray | None = None
    back: np.ndarray | None = None
    band: tuple[int, int] = (0, 0)       # (lband, uband) of the interleaved Jacobian
    pattern: tuple | None = None          # (rows, cols) of the interleaved Jacobian's structure
    compiled: CompiledScene | None = None
    points: list = field(default_factory=list)
    table: list = field(default_factory=list)
    comparison: list = field(default_factory=list)

    @property
    def second_order(self) -> bool:
        return self.dynamics.order == 2

    @property
    def grid(self) -> np.ndarray:
        return np.linspace(0.0, self.t_end, self.outputs + 1)

    @property
    def size(self) -> int:
        return self.y0.size

    @property
    def y0(self) -> np.ndarray:
        return self.flat(self.state)

    def flat(self, state) -> np.ndarray:
        return state if isinstance(state, np.ndarray) else state.flat()

    def measured(self, flat: np.ndarray) -> np.ndarray:
        """What the error is measured on: the state (first order), the positions (second order) or the handle."""
        if self.observed is not None:
            return flat[..., self.observed]
        return flat[..., :self.ndof] if self.second_order else flat

    @property
    def error_on(self) -> str:
        if self.observed is not None:
            return "handle position"
        return "positions" if self.second_order else "state"

    @property
    def reference_label(self) -> str:
        if self.exact is not None:
            return "analytic"
        return REFERENCES[self.reference_by][0]

    @property
    def check_label(self) -> str | None:
        return None if self.exact is not None else REFERENCES[self.reference_by][1]

    def rhs(self, t, y):
        if not self.second_order:
            return self.dynamics.rhs(y)
        return self.dynamics.first_order_rhs(t, y)

    def jacobian(self, t, y):
        if not self.second_order:
            return sp.csc_matrix(self.dynamics.jacobian(y))
        return self.dynamics.first_order_jacobian(t, y)


# -- scenes -------------------------------------------------------------------------


def first_order(name, dynamics, X0, t_end, outputs):
    return Problem(name, dynamics, np.asarray(X0, dtype=float), t_end, outputs, True,
                   exact=lambda t: dynamics.exact(np.asarray(X0, dtype=float), t))


def particle_second_order(k, *, t_end, outputs, m=1.0, c=None, y0=0.1, fx=1.0, fy=10.0, name=None):
    """m p'' = f + [0, -k y] - c v with a damping ratio 0.1 by default; exact solution per axis."""
    c = 0.2 * math.sqrt(k * m) if c is None else c
    system = lib.MassSpringSystem(lib.particle_on_line_scene(k=k, m=m, c=c))
    state = lib.SecondOrderState(np.array([0.0, y0]), np.array([0.0, 0.0]))

    def exact(t):
        # x: m x'' = fx - c x', x(0) = x'(0) = 0
        x = fx / c * (t - m / c * (1.0 - math.exp(-c / m * t)))
        # y: damped oscillator about y* = fy / k
        w0, zeta = math.sqrt(k / m), c / (2.0 * math.sqrt(k * m))
        wd = w0 * math.sqrt(1.0 - zeta * zeta)
        a = y0 - fy / k
        y = fy / k + math.exp(-zeta * w0 * t) * a * (math.cos(wd * t) + zeta * w0 / wd * math.sin(wd * t))
        return np.array([x, y])

    name = f"particle, 2nd order, k={k:.0e}".replace("e+0", "e") if name is None else name
    problem = Problem(name, system.bind((fx, fy)), state, t_end, outputs, True, ndof=2)
    problem.exact = lambda t: np.concatenate([exact(t), [0.0, 0.0]])
    return problem


def scene_problem(spec, *, t_end, outputs):
    return mass_spring_problem(spec, lib.load_scene(spec), t_end=t_end, outputs=outputs)


def mass_spring_problem(name, setup, *, t_end, outputs, **fields):
    """A mass-spring scene dragged at its handle by :data:`DRAG`; ``fields``: more of :class:`Problem`'s."""
    system = lib.MassSpringSystem(setup.scene)
    state = system.initial_state(setup.positions, setup.velocities)
    drag = np.array(DRAG[:setup.scene.dim])
    return Problem(name, system.bind(drag), state, t_end, outputs, False, ndof=state.x.size, **fields)


def stiff_problem(key: str, quick: bool) -> Problem:
    """Issue 22's stiff scenes, observed every :data:`OBSERVATION_INTERVAL` on the handle's position."""
    t_end = STIFF_SECONDS[key][1 if quick else 0]
    outputs = int(round(t_end / OBSERVATION_INTERVAL))
    if key == "stiff_particle":
        problem = particle_second_order(t_end=t_end, outputs=outputs, name=key, **STIFF_PARTICLE)
        problem.observed, problem.stiff = np.arange(2), True  # the particle is the handle
        return problem
    setup = hanging_chain() if key == "hanging_chain" else stiff_cloth()
    return mass_spring_problem(key, setup, t_end=t_end, outputs=outputs, observed=handle_dofs(setup.scene),
                               stiff=True, reference_by="dop853")


def large_cloth_problem(quick: bool) -> Problem:
    """Issue 25's large cloth: cloth:100 at the FMU defaults (k = 1e3, undamped), falling from flat, dragged.

    Observed every :data:`OBSERVATION_INTERVAL` on the handle's position like the stiff scenes; only the
    contestants of :data:`LARGE_CLOTH_METHODS` run, at :data:`LARGE_CLOTH_SUBSTEPS`, and no peer.
    """
    which = 1 if quick else 0
    t_end = LARGE_CLOTH_SECONDS[which]
    setup = large_cloth(LARGE_CLOTH_WIDTHS[which])
    contest = Contest(methods=LARGE_CLOTH_METHODS, adaptive=LARGE_CLOTH_ADAPTIVE,
                      substeps=LARGE_CLOTH_SUBSTEPS[which], numpy_path=False, peers=False,
                      max_work=LARGE_CLOTH_MAX_WORK)
    return mass_spring_problem("large_cloth", setup, t_end=t_end, outputs=int(round(t_end / OBSERVATION_INTERVAL)),
                               observed=handle_dofs(setup.scene), stiff=True, reference_by="large", contest=contest)


#: Scenes run only when named (``--scenes``): key -> factory of ``quick``
OPTIONAL_SCENES = {"large_cloth": large_cloth_problem}


def catalogue(quick: bool) -> dict[str, Callable[[], Problem]]:
    """The default scenes by key, in order: name -> factory."""
    outputs = 10 if quick else 20
    scenes = {
        "decay": lambda: first_order("decay, k=1e4", lib.Decay(1e4), [1.0], 1.0, outputs),
        "particle1": lambda: first_order("particle, 1st order, k=1e6", lib.ParticleOnLineFirstOrder(1e6, 1.0, 10.0),
                                         [0.0, 0.1], 1.0, outputs),
        # second order: resolve a window of the damped oscillation (about 8 of its periods)
        "particle2": lambda: particle_second_order(1e6, t_end=50.0 / math.sqrt(1e6), outputs=outputs),
    }
    for spec in (("chain:10", "cloth:4") if quick else ("chain:50", "chain:500", "cloth:10")):
        scenes[spec] = lambda spec=spec: scene_problem(spec, t_end=0.1 if quick else 0.5, outputs=outputs)
    for key in STIFF_SECONDS:
        scenes[key] = lambda key=key: stiff_problem(key, quick)
    return scenes


def select(keys: list[str] | None, quick: bool) -> list[Problem]:
    """The scenes named by key (``decay``, ``particle1``, ``particle2``, ``hanging_chain``, ..., or one of
    :data:`OPTIONAL_SCENES`), full name, or any ``chain:N`` / ``cloth:W``; without keys the default ones."""
    scenes = catalogue(quick)
    if not keys:
        return [make() for make in scenes.values()]
    found = []
    for key in keys:
        if key in scenes:
            found.append(scenes[key]())
        elif key in OPTIONAL_SCENES:
            found.append(OPTIONAL_SCENES[key](quick))
        elif key.startswith(("chain:", "cloth:")):
            found.append(scene_problem(key, t_end=0.1 if quick else 0.5, outputs=10 if quick else 20))
        else:
            by_name = {problem.name: problem for problem in (make() for make in scenes.values())}
            if key not in by_name:
                raise SystemExit(f"unknown scene {key!r}; valid: {', '.join([*scenes, *OPTIONAL_SCENES])}, "
                                 f"chain:N, cloth:W, or a full name ({', '.join(by_name)})")
            found.append(by_name[key])
    return found


def scipy_reference(problem: Problem, method: str, *, rhs: Callable | None = None,
                    tolerance: float = REFERENCE_TOLERANCE) -> np.ndarray:
    """scipy's ``method`` at rtol = atol = ``tolerance`` over the grid (Radau with the analytic Jacobian), on
    ``rhs(t, y)`` (default: the library's right-hand side)."""
    options = {"jac": problem.jacobian} if method == "Radau" else {}
    solution = solve_ivp(problem.rhs if rhs is None else rhs, (0.0, problem.t_end), problem.y0, method=method,
                         t_eval=problem.grid, rtol=tolerance, atol=tolerance, **options)
    if not solution.success:
        raise RuntimeError(f"{problem.name}: reference {method} failed: {solution.message}")
    return solution.y.T


def compiled_cvode_reference(problem: Problem) -> np.ndarray:
    return cvode_run(problem, problem.compiled.rhsfn, REFERENCE_TOLERANCE, "BDF", "band", None)


def compiled_dop853_reference(problem: Problem) -> np.ndarray:
    """scipy DOP853 at :data:`LARGE_REFERENCE_TOLERANCE` on the compiled right-hand side (2.2 ms a call on
    cloth:100 against the library's 5-6 ms on the numpy path, which made DOP853 at 1e-12 take 14 min)."""
    rhsfn, order, back = problem.compiled.rhsfn, problem.order, problem.back
    interleaved = np.empty(problem.size)

    def rhs(t, y):
        rhsfn(t, y[order], interleaved)
        return interleaved[back]

    return scipy_reference(problem, "DOP853", rhs=rhs, tolerance=LARGE_REFERENCE_TOLERANCE)


def dopri5_reference(problem: Problem) -> np.ndarray:
    """Our compiled dopri5, adaptive at :data:`LARGE_CHECK_TOLERANCE`, over the grid."""
    return ours(problem, lambda: lib.make_method("dopri5"), 0.0, LARGE_CHECK_TOLERANCE, False).trajectory


#: ``Problem.reference_by`` -> (reference, its check): labels and trajectories, shape (outputs + 1, states)
REFERENCES = {
    "radau": (f"scipy Radau rtol=atol={REFERENCE_TOLERANCE:g}", f"scipy DOP853 rtol=atol={REFERENCE_TOLERANCE:g}",
              lambda problem: scipy_reference(problem, "Radau"), lambda problem: scipy_reference(problem, "DOP853")),
    "dop853": (f"scipy DOP853 rtol=atol={REFERENCE_TOLERANCE:g}",
               f"compiled CVODE BDF band rtol=atol={REFERENCE_TOLERANCE:g}",
               lambda problem: scipy_reference(problem, "DOP853"), compiled_cvode_reference),
    "large": (f"scipy DOP853 rtol=atol={LARGE_REFERENCE_TOLERANCE:g} on the compiled right-hand side",
              f"our compiled dopri5 adaptive tolerance={LARGE_CHECK_TOLERANCE:g}",
              compiled_dop853_reference, dopri5_reference),
}


def set_reference(problem: Problem) -> None:
    """The measured quantity on the grid: analytic, or numerical and checked (needs :func:`compile_scene` first)."""
    if problem.exact is not None:
        problem.reference = problem.measured(np.array([problem.exact(t) for t in problem.grid]))
        return
    _, _, reference, check = REFERENCES[problem.reference_by]
    problem.reference = problem.measured(reference(problem))
    problem.reference_check = float(np.max(np.abs(problem.reference - problem.measured(check(problem)))))


def set_layout(problem: Problem) -> None:
    """The per-particle interleaving and the band of the interleaved Jacobian (from its sparsity at a random state)."""
    size = problem.size
    if problem.second_order:
        scene = problem.dynamics.system.scene
        dim, n = scene.dim, scene.n_particles
        p, a = np.arange(n)[:, None] * dim, np.arange(dim)[None, :]
        problem.order = np.concatenate([p + a, problem.ndof + p + a], axis=1).ravel()
    else:
        problem.order = np.arange(size)
    problem.back = np.argsort(problem.order)
    jacobian = problem.jacobian(0.0, random_state(problem)).tocoo()
    rows, cols = problem.back[jacobian.row], problem.back[jacobian.col]
    problem.pattern = (rows, cols)
    problem.band = (int(max(0, np.max(rows - cols, initial=0))), int(max(0, np.max(cols - rows, initial=0))))


def random_state(problem: Problem) -> np.ndarray:
    """A generic state near the initial one (no accidental zeros in the Jacobian), pinned particles at rest."""
    generator = np.random.default_rng(1)
    y = problem.y0 + 0.01 * generator.standard_normal(problem.size)
    if problem.second_order:
        pinned = np.repeat(problem.dynamics.system.scene.pinned, problem.dynamics.system.scene.dim)
        y[problem.ndof:][pinned] = 0.0
    return y


def errors_of(problem: Problem, trajectory: np.ndarray) -> tuple[float, float]:
    difference = np.abs(problem.measured(trajectory) - problem.reference)
    if not np.all(np.isfinite(difference)):
        return math.inf, math.inf
    return float(np.max(difference[-1])), float(np.max(difference))


# -- the compiled right-hand side (numba) -------------------------------------------


def _mass_spring_rhs(y, yp, dim, first, second, stiffness, rest_length, damping, line_particles, line_points,
                     line_directions, line_stiffness, linear_damping, weight, inverse_mass, handle, drag):
    """``yp = (v, M^-1 f(x, v))`` per particle, the state interleaved ``[x_p, v_p]``; pinned particles (zero inverse mass) at rest.

    Springs with rest length and damping along the spring, penalty lines,
    linear damping, gravity (``weight``: ``m g`` per dof) and the drag on the
    handle (``handle < 0``: none). One loop over springs, nothing vectorised.
    """
    stride = 2 * dim
    for p in range(inverse_mass.shape[0]):
        base = stride * p
        for a in range(dim):
            yp[base + a] = y[base + dim + a]
            yp[base + dim + a] = weight[p * dim + a] - linear_damping * y[base + dim + a]
    for s in range(first.shape[0]):
        i, j = stride * first[s], stride * second[s]
        squared = 0.0
        dot = 0.0
        for a in range(dim):
            d = y[i + a] - y[j + a]
            squared += d * d
            dot += d * (y[i + dim + a] - y[j + dim + a])
        length = math.sqrt(squared)
        inverse = 1.0 / length if length > 0.0 else 0.0
        # f_i = -k (1 - L/l) d - c (u.w) u = -(k (1 - L/l) + c (d.w) / l^2) d
        scale = stiffness[s] * (1.0 - rest_length[s] * inverse) + damping[s] * dot * inverse * inverse
        for a in range(dim):
            f = -scale * (y[i + a] - y[j + a])
            yp[i + dim + a] += f
            yp[j + dim + a] -= f
    for q in range(line_particles.shape[0]):
        base = stride * line_particles[q]
        along = 0.0
        for a in range(dim):
            along += (y[base + a] - line_points[q, a]) * line_directions[q, a]
        for a in range(dim):
            offset = y[base + a] - line_points[q, a]
            yp[base + dim + a] -= line_stiffness[q] * (offset - along * line_directions[q, a])
    if handle >= 0:
        for a in range(dim):
            yp[stride * handle + dim + a] += drag[a]
    for p in range(inverse_mass.shape[0]):
        for a in range(dim):
            yp[stride * p + dim + a] *= inverse_mass[p]


def _mass_spring_jacobian(y, JJ, dim, lband, uband, first, second, stiffness, rest_length, damping, line_particles,
                          line_directions, line_stiffness, linear_damping, inverse_mass):
    """The exact Jacobian of :func:`_mass_spring_rhs` into the band of the dense ``JJ`` (outside it is left alone)."""
    size = y.shape[0]
    for r in range(size):
        for c in range(max(0, r - lband), min(size, r + uband + 1)):
            JJ[r, c] = 0.0
    stride = 2 * dim
    for p in range(inverse_mass.shape[0]):
        for a in range(dim):
            JJ[stride * p + a, stride * p + dim + a] = 1.0
            JJ[stride * p + dim + a, stride * p + dim + a] -= inverse_mass[p] * linear_damping
    for q in range(line_particles.shape[0]):
        p = line_particles[q]
        k = line_stiffness[q] * inverse_mass[p]
        for a in range(dim):
            for b in range(dim):
                projector = (1.0 if a == b else 0.0) - line_directions[q, a] * line_directions[q, b]
                JJ[stride * p + dim + a, stride * p + b] -= k * projector
    for s in range(first.shape[0]):
        i, j = first[s], second[s]
        xi, xj = stride * i, stride * j
        d0 = y[xi] - y[xj]
        d1 = y[xi + 1] - y[xj + 1]
        d2 = y[xi + 2] - y[xj + 2] if dim == 3 else 0.0
        w0 = y[xi + dim] - y[xj + dim]
        w1 = y[xi + dim + 1] - y[xj + dim + 1]
        w2 = y[xi + dim + 2] - y[xj + dim + 2] if dim == 3 else 0.0
        length = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        inverse = 1.0 / length if length > 0.0 else 0.0
        u = (d0 * inverse, d1 * inverse, d2 * inverse)
        closing = u[0] * w0 + u[1] * w1 + u[2] * w2
        pw = (w0 - closing * u[0], w1 - closing * u[1], w2 - closing * u[2])
        k, c = stiffness[s], damping[s]
        ratio = rest_length[s] * inverse
        c_over_l = c * inverse
        mi, mj = inverse_mass[i], inverse_mass[j]
        for r in range(dim):
            for q in range(dim):
                # df_i/dx_i = -k [(1 - L/l) I + (L/l) u u^T] - (c/l) [(u.w) P + u (P w)^T],  df_i/dv_i = -c u u^T
                delta = 1.0 if r == q else 0.0
                value = -k * ratio * u[r] * u[q] - k * (1.0 - ratio) * delta
                value -= c_over_l * (closing * (delta - u[r] * u[q]) + u[r] * pw[q])
                velocity = -c * u[r] * u[q]
                JJ[xi + dim + r, xi + q] += mi * value
                JJ[xi + dim + r, xj + q] -= mi * value
                JJ[xj + dim + r, xi + q] -= mj * value
                JJ[xj + dim + r, xj + q] += mj * value
                JJ[xi + dim + r, xi + dim + q] += mi * velocity
                JJ[xi + dim + r, xj + dim + q] -= mi * velocity
                JJ[xj + dim + r, xi + dim + q] -= mj * velocity
                JJ[xj + dim + r, xj + dim + q] += mj * velocity


def _linear_rhs(y, yp, lam, b):
    """``yp = lam y + b`` per component: the decoupled first-order scenes."""
    for i in range(y.shape[0]):
        yp[i] = lam[i] * y[i] + b[i]


def _linear_jacobian(JJ, lam):
    for i in range(lam.shape[0]):
        JJ[i, i] = lam[i]


_KERNELS = {}


def kernels():
    """The four kernels, compiled once per process (numba is imported here, not with the module)."""
    if not _KERNELS:
        from numba import njit

        for function in (_mass_spring_rhs, _mass_spring_jacobian, _linear_rhs, _linear_jacobian):
            _KERNELS[function.__name__.lstrip("_")] = njit(cache=False, nogil=True)(function)
    return _KERNELS


@dataclass
class CompiledScene:
    """CVODE's ``rhsfn`` and ``jacfn`` for a scene, compiled: numba closures over the scene's arrays.

    The closures take only ``(t, y, yp[, JJ])``: numba's dispatch of the
    kernels' 17 array arguments costs about 2 us per call, the closures' 0.5 us.
    """

    rhsfn: Callable
    jacfn: Callable | None  # None where no peer runs (its check needs a dense N x N matrix, 29 GB on cloth:100)
    rhs_discrepancy: float
    jacobian_discrepancy: float | None
    compile_seconds: float


def compile_scene(problem: Problem) -> CompiledScene:
    """Compile the scene's right-hand side and Jacobian and check them against the library's; SystemExit if they differ.

    The Jacobian only where the peers run (CVODE is its only user; the check fills a dense matrix).
    """
    from numba import njit

    started = time.perf_counter()
    compiled = kernels()
    lband, uband = problem.band
    if problem.second_order:
        scene, drag = problem.dynamics.system.scene, problem.dynamics.drag
        dim, n = scene.dim, scene.n_particles
        springs, lines = scene.springs, scene.penalty_lines
        empty_int, empty = np.zeros(0, dtype=np.int64), np.zeros(0)
        first = springs.pairs[:, 0].copy() if springs is not None else empty_int
        second = springs.pairs[:, 1].copy() if springs is not None else empty_int
        stiffness = springs.stiffness if springs is not None else empty
        rest_length = springs.rest_length if springs is not None else empty
        damping = springs.damping if springs is not None else empty
        line_particles = lines.particles if lines is not None else empty_int
        line_points = lines.points if lines is not None else np.zeros((0, dim))
        line_directions = lines.directions if lines is not None else np.zeros((0, dim))
        line_stiffness = lines.stiffness if lines is not None else empty
        linear_damping = float(scene.linear_damping)
        weight = (np.zeros(n * dim) if scene.gravity is None
                  else (scene.mass[:, None] * scene.gravity[None, :]).ravel())
        inverse_mass = np.where(scene.pinned, 0.0, 1.0 / scene.mass)
        handle = -1 if (drag is None or scene.handle is None) else int(scene.handle)
        drag = np.zeros(dim) if drag is None else np.asarray(drag, dtype=float)
        rhs_kernel, jacobian_kernel = compiled["mass_spring_rhs"], compiled["mass_spring_jacobian"]

        def rhsfn(t, y, yp):
            rhs_kernel(y, yp, dim, first, second, stiffness, rest_length, damping, line_particles, line_points,
                       line_directions, line_stiffness, linear_damping, weight, inverse_mass, handle, drag)

        def jacfn(t, y, yp, JJ):
            jacobian_kernel(y, JJ, dim, lband, uband, first, second, stiffness, rest_length, damping, line_particles,
                            line_directions, line_stiffness, linear_damping, inverse_mass)
    else:
        _kind, lam, b = problem.dynamics.decoupled_modes()
        lam, b = np.array(lam, dtype=float), np.array(b, dtype=float)
        rhs_kernel, jacobian_kernel = compiled["linear_rhs"], compiled["linear_jacobian"]

        def rhsfn(t, y, yp):
            rhs_kernel(y, yp, lam, b)

        def jacfn(t, y, yp, JJ):
            jacobian_kernel(JJ, lam)

    rhsfn, jacfn = njit(cache=False)(rhsfn), njit(cache=False)(jacfn)
    y = random_state(problem)
    interleaved = y[problem.order]
    interleaved.setflags(write=False)  # as CVODE passes y (and yp to jacfn): compiled for read-only arrays here
    yp = np.empty_like(interleaved)
    rhsfn(0.0, interleaved, yp)
    yp.setflags(write=False)
    expected = problem.rhs(0.0, y)[problem.order]
    rhs_discrepancy = float(np.max(np.abs(yp - expected)) / max(1.0, np.max(np.abs(expected))))
    if not problem.contest.peers:
        if not rhs_discrepancy <= KERNEL_TOLERANCE:
            raise SystemExit(f"{problem.name}: the compiled right-hand side does not match the library's (relative "
                             f"discrepancy {rhs_discrepancy:.1e}, allowed {KERNEL_TOLERANCE:g}); fix the kernel in "
                             "benchmarks/work_precision.py before comparing against it")
        return CompiledScene(rhsfn, None, rhs_discrepancy, None, time.perf_counter() - started)
    JJ = np.full((problem.size, problem.size), np.nan)  # the kernel must write the whole band and nothing else
    jacfn(0.0, interleaved, yp, JJ)
    size = problem.size
    band = np.tri(size, size, uband, dtype=bool) & ~np.tri(size, size, -lband - 1, dtype=bool)
    expected_jacobian = problem.jacobian(0.0, y).toarray()[np.ix_(problem.order, problem.order)]
    jacobian_discrepancy = float(np.max(np.abs(np.where(band, JJ, 0.0) - expected_jacobian), initial=0.0)
                                 / max(1.0, np.max(np.abs(expected_jacobian))))
    if not np.all(np.isfinite(JJ[band])):
        jacobian_discrepancy = math.inf
    outside = bool(np.any(expected_jacobian[~band] != 0) or np.any(np.isfinite(JJ[~band])))
    if not (rhs_discrepancy <= KERNEL_TOLERANCE and jacobian_discrepancy <= KERNEL_TOLERANCE) or outside:
        raise SystemExit(f"{problem.name}: the compiled right-hand side or Jacobian does not match the library's "
                         f"(relative discrepancy {rhs_discrepancy:.1e} / {jacobian_discrepancy:.1e}, allowed "
                         f"{KERNEL_TOLERANCE:g}; entries outside the band {problem.band}: {outside}); "
                         f"fix the kernels in benchmarks/work_precision.py before comparing against them")
    return CompiledScene(rhsfn, jacfn, rhs_discrepancy, jacobian_discrepancy, time.perf_counter() - started)


# -- the runs -----------------------------------------------------------------------


class OurRun(NamedTuple):
    """What a run of ours returns besides the trajectory: the steps its method redid (``rejected_steps``)."""

    trajectory: np.ndarray
    rejected_steps: int


def ours(problem: Problem, make_method: Callable, h: float, tolerance: float, stepwise: bool,
         compiled: bool | None = None) -> OurRun:
    """Our method over the output grid, interval by interval, carrying the controller's proposal.

    ``compiled=False``: the numpy path (family "ours, numpy"), where a scene would otherwise step compiled.
    Each interval may do the scene's ``contest.max_work``.
    A step the method refuses raises :class:`integrator.StepFailure` (the sweep records the point as failed).
    """
    scheme = make_method()
    solver = DeadlineSolver()
    grid = problem.grid
    state, proposal = problem.state, lib.StepProposal()
    trajectory = [problem.flat(state)]
    rejected = 0
    for start, end in zip(grid[:-1], grid[1:]):
        result = lib.advance(problem.dynamics, state, scheme, end - start, h, solver=solver, stepwise=stepwise,
                             tolerance=tolerance, proposal=proposal, compiled=compiled,
                             max_work=problem.contest.max_work)
        state, proposal = result.state, result.proposal
        rejected += result.rejected_steps
        trajectory.append(problem.flat(state))
        Deadline.check()
    return OurRun(np.array(trajectory), rejected)


def scipy_run(problem: Problem, method: str, tolerance: float) -> np.ndarray:
    if method == "DOP853":
        jacobian = None
    elif method == "LSODA":  # LSODA takes dense Jacobians only
        jacobian = lambda t, y: problem.jacobian(t, y).toarray()  # noqa: E731
    else:
        jacobian = problem.jacobian

    def fun(t, y):
        Deadline.check()
        return problem.rhs(t, y)

    options = {} if jacobian is None else {"jac": jacobian}
    solution = solve_ivp(fun, (0.0, problem.t_end), problem.y0, method=method, t_eval=problem.grid, rtol=tolerance,
                         atol=tolerance, **options)
    if not solution.success or solution.y.shape[1] != problem.grid.size:
        raise lib.StepFailure(f"scipy {method}: {solution.message}")
    return solution.y.T


def python_rhsfn(problem: Problem) -> Callable:
    """CVODE's ``rhsfn`` on the library's right-hand side, in the interleaved order."""
    order, back, rhs = problem.order, problem.back, problem.rhs

    def rhsfn(t, y, yp):
        Deadline.check()
        yp[:] = rhs(t, y[back])[order]

    return rhsfn


def python_jacfn(problem: Problem) -> Callable:
    """CVODE's ``jacfn`` from the library's analytic Jacobian: its entries scattered into the dense buffer."""
    back, jacobian = problem.back, problem.jacobian
    rows, cols = problem.pattern

    def jacfn(t, y, yp, JJ):
        coo = jacobian(t, y[back]).tocoo()
        JJ[rows, cols] = 0.0  # an entry that is zero now may be missing from this matrix
        JJ[back[coo.row], back[coo.col]] = coo.data

    return jacfn


def cvode_run(problem: Problem, rhsfn: Callable, tolerance: float, method: str, linsolver: str,
              jacfn: Callable | None) -> np.ndarray:
    """CVODE (scikit-sundae) over the output grid, output by output; the trajectory in the library's order."""
    from sksundae.cvode import CVODE

    options = dict(method=method, rtol=tolerance, atol=tolerance, linsolver=linsolver, jacfn=jacfn,
                   max_num_steps=CVODE_MAX_STEPS)
    if linsolver == "band":
        options.update(lband=problem.band[0], uband=problem.band[1])
    solver = CVODE(rhsfn, **options)
    grid = problem.grid
    y0 = problem.y0[problem.order]
    solver.init_step(0.0, y0)
    trajectory = [y0]
    for t in grid[1:]:
        result = solver.step(t, tstop=problem.t_end)
        if not result.success:
            raise lib.StepFailure(f"cvode {method} {linsolver}: {result.message}")
        trajectory.append(np.array(result.y, dtype=float))
        Deadline.check()
    return np.array(trajectory)[:, problem.back]


def timed_median(run, repeats: int, budget: float) -> tuple[float, np.ndarray, int]:
    """``(median seconds, result, runs timed)``: a warm-up, then ``repeats`` runs (the warm-up alone when over budget)."""
    def once():
        start = time.perf_counter()
        Deadline.at = start + RUN_LIMIT_FACTOR * budget
        try:
            value = run()
        finally:
            Deadline.at = math.inf
        return time.perf_counter() - start, value

    first, result = once()  # warm-up (caches, first-call costs); also the result
    if repeats <= 1 or first > budget:
        return first, result, 1
    times = [once()[0] for _ in range(repeats)]
    return statistics.median(times), result, repeats


FAILURES = (lib.StepFailure, ValueError, np.linalg.LinAlgError, RuntimeError, ZeroDivisionError, OverflowError)


def sweep(problem: Problem, contestant: str, family: str, settings, run, repeats: int, budget: float) -> None:
    """Run ``run(setting)`` over ``settings`` (coarse to fine) until over budget or below SMALLEST_ERROR."""
    for setting in settings:
        try:
            with np.errstate(all="ignore"):
                seconds, trajectory, runs = timed_median(lambda: run(setting), repeats, budget)
            extra = {}
            if isinstance(trajectory, OurRun):
                trajectory, extra["rejected_steps"] = trajectory
            final, maximum = errors_of(problem, trajectory)
        except RunLimit as limit:
            problem.points.append(dict(contestant=contestant, family=family, setting=setting, failed=str(limit)))
            break
        except FAILURES as failure:
            problem.points.append(dict(contestant=contestant, family=family, setting=setting,
                                       failed=f"{type(failure).__name__}: {failure}"[:200]))
            continue
        problem.points.append(dict(contestant=contestant, family=family, setting=setting, seconds=seconds,
                                   final_error=final, max_error=maximum, runs=runs, **extra))
        if seconds > budget or maximum < SMALLEST_ERROR:
            break


def our_contestants(problem: Problem) -> list[tuple[str, Callable]]:
    """Fixed-step contestants of ours: ``(label, method factory)``."""
    if problem.contest.methods is not None:
        return [(name, lambda name=name: lib.make_method(name)) for name in problem.contest.methods]
    found = [(name, lambda name=name: lib.make_method(name)) for name in lib.METHODS
             if problem.second_order or name != "symplectic_euler"]
    found += [(f"extrapolated_euler/order{k}", lambda k=k: lib.ExtrapolatedEuler(k)) for k in EXTRAPOLATION_ORDERS]
    return found


def numpy_contestants() -> list[tuple[str, Callable]]:
    """Fixed-step contestants of the numpy path: the implicit one-step methods (the explicit ones are cheap anywhere)."""
    found = [(name, lambda name=name: lib.make_method(name)) for name in ("trapezoidal", "sdirk2", "rosenbrock")]
    found += [(f"extrapolated_euler/order{k}", lambda k=k: lib.ExtrapolatedEuler(k)) for k in EXTRAPOLATION_ORDERS]
    return found


def peer_contestants(problem: Problem) -> list[tuple[str, str, Callable]]:
    """``(label, family, run(tolerance))`` of every peer on this scene."""
    rhsfn = python_rhsfn(problem)
    found = [
        ("cvode BDF band", "peer", lambda tol: cvode_run(problem, rhsfn, tol, "BDF", "band", None)),
        ("cvode Adams band", "peer", lambda tol: cvode_run(problem, rhsfn, tol, "Adams", "band", None)),
    ]
    if problem.size <= DENSE_MAX_STATES:
        jacfn = python_jacfn(problem)
        found.append(("cvode BDF dense", "peer", lambda tol: cvode_run(problem, rhsfn, tol, "BDF", "dense", jacfn)))
    found += [(f"scipy {method}", "peer", lambda tol, m=method: scipy_run(problem, m, tol))
              for method in ("Radau", "BDF", "LSODA", "DOP853")]
    compiled = problem.compiled
    found += [
        ("compiled cvode BDF band", "compiled peer",
         lambda tol: cvode_run(problem, compiled.rhsfn, tol, "BDF", "band", None)),
        ("compiled cvode Adams band", "compiled peer",
         lambda tol: cvode_run(problem, compiled.rhsfn, tol, "Adams", "band", None)),
        ("compiled cvode BDF band, analytic J", "compiled peer",
         lambda tol: cvode_run(problem, compiled.rhsfn, tol, "BDF", "band", compiled.jacfn)),
    ]
    return found


def fixed_steps(problem: Problem, quick: bool) -> list[float]:
    """Our fixed steps, coarse to fine: ``t_end / n`` over the step counts, or the scene's own substeps."""
    if problem.contest.substeps is not None:
        return [OBSERVATION_INTERVAL / m for m in problem.contest.substeps]
    return [problem.t_end / n for n in (QUICK_STEP_COUNTS if quick else STEP_COUNTS)]


def measure(problem: Problem, repeats: int, budget: float, quick: bool) -> None:
    steps = fixed_steps(problem, quick)
    tolerances = QUICK_TOLERANCES if quick else TOLERANCES
    contest = problem.contest
    for label, make in our_contestants(problem):
        sweep(problem, label, "ours", steps, lambda h, make=make: ours(problem, make, h, 0.0, False), repeats, budget)
        if problem.closed_form:
            sweep(problem, f"{label}/stepwise", "ours", steps,
                  lambda h, make=make: ours(problem, make, h, 0.0, True), repeats, budget)
    for name in (lib.ADAPTIVE_METHODS if contest.adaptive is None else contest.adaptive):
        sweep(problem, f"{name}/adaptive", "ours", tolerances,
              lambda tol, name=name: ours(problem, lambda: lib.make_method(name), 0.0, tol, False), repeats, budget)
    if problem.second_order and not problem.closed_form and contest.numpy_path:
        # the numpy path where the scene steps compiled: issue "Method core"'s goal is for it
        for label, make in numpy_contestants():
            sweep(problem, f"{label}/numpy", "ours, numpy", steps,
                  lambda h, make=make: ours(problem, make, h, 0.0, False, compiled=False), repeats, budget)
        for name in lib.ADAPTIVE_METHODS:
            sweep(problem, f"{name}/adaptive/numpy", "ours, numpy", tolerances,
                  lambda tol, name=name: ours(problem, lambda: lib.make_method(name), 0.0, tol, False, compiled=False),
                  repeats, budget)
    if contest.peers:
        for label, family, run in peer_contestants(problem):
            sweep(problem, label, family, tolerances, run, repeats, budget)


# -- tables and goals ---------------------------------------------------------------


def time_to_reach(points, level: float) -> float | None:
    """Interpolated run time at which the maximum error reaches ``level`` (None if it never does)."""
    good = sorted(((p["max_error"], p["seconds"]) for p in points if "seconds" in p and math.isfinite(p["max_error"])),
                  key=lambda e: -e[0])
    reached = [(e, s) for e, s in good if e <= level]
    if not reached:
        return None
    fastest_reaching = min(s for e, s in reached)
    # interpolate from the cheapest point above the level but within INTERPOLATION_SPAN of it (not from a
    # blown-up run, whose error says nothing about the cost of the level) to the cheapest point at or below it
    above = [(e, s) for e, s in good if level < e <= INTERPOLATION_SPAN * level]
    if not above:
        return fastest_reaching
    e_hi, s_hi = min(above, key=lambda p: p[1])
    e_lo, s_lo = min(reached, key=lambda p: p[1])
    if e_lo <= 0 or s_lo <= s_hi:
        return fastest_reaching
    fraction = (math.log(e_hi) - math.log(level)) / (math.log(e_hi) - math.log(max(e_lo, 1e-300)))
    return min(fastest_reaching, math.exp(math.log(s_hi) + fraction * (math.log(s_lo) - math.log(s_hi))))


def table(points: list[dict], levels=LEVELS) -> list[dict]:
    """Per contestant: its family and the time to reach each level."""
    rows = []
    for contestant in dict.fromkeys(p["contestant"] for p in points):
        mine = [p for p in points if p["contestant"] == contestant]
        rows.append(dict(contestant=contestant, family=mine[0]["family"],
                         times={f"{level:g}": time_to_reach(mine, level) for level in levels}))
    return rows


def best_of(rows: list[dict], family: str, key: str, *, kind: str | None = None, stepwise: bool = False) -> dict | None:
    """The row of ``family`` fastest to ``key``; ``kind``: only "implicit" or "explicit" methods of ours;
    ``stepwise``: only the ``/stepwise`` runs (where a closed form would make every step size cost the same)."""
    reaching = [r for r in rows if r["family"] == family and r["times"][key] is not None
                and (kind is None or method_kind(r["contestant"]) == kind)
                and (not stepwise or r["contestant"].endswith("/stepwise"))]
    return min(reaching, key=lambda r: r["times"][key], default=None)


def method_kind(contestant: str) -> str | None:
    """ "explicit" or "implicit" for a contestant of ours (by its method's declaration), None for a peer."""
    method = lib.METHODS.get(contestant.split("/")[0])
    if method is None:
        return None
    return "explicit" if method.explicit else "implicit"


def ratio(slower: dict | None, faster: dict | None, key: str) -> float | None:
    """``slower / faster`` time at ``key`` (None unless both reach the level)."""
    if slower is None or faster is None:
        return None
    return slower["times"][key] / faster["times"][key]


def compare(problem: Problem) -> list[dict]:
    """Per error level: the best of each family and the ratios of the best peers' times to ours.

    ``peer_over_ours``, ``compiled_over_ours``: best Python-side / compiled peer against the best of
    ours; ``peer_over_numpy``: the best Python-side peer against the best of our numpy path.
    ``explicit_over_implicit``, ``compiled_over_implicit``: the best explicit method of ours and the
    best compiled peer against the best implicit method of ours (issue 22), both of ours from the
    ``/stepwise`` runs where the scene has a closed form (which costs the same at every step size).
    """
    rows = []
    for level in LEVELS:
        key = f"{level:g}"
        best = {family: best_of(problem.table, family, key) for family in FAMILIES}
        for kind in ("implicit", "explicit"):
            best[kind] = best_of(problem.table, "ours", key, kind=kind, stepwise=problem.closed_form)
        row = dict(scene=problem.name, level=level)
        for family, prefix in (*zip(FAMILIES, ("ours", "numpy", "peer", "compiled")),
                               ("implicit", "implicit"), ("explicit", "explicit")):
            row[f"best_{prefix}"] = best[family]["contestant"] if best[family] else None
            row[f"{prefix}_seconds"] = best[family]["times"][key] if best[family] else None
        row["peer_over_ours"] = ratio(best["peer"], best["ours"], key)
        row["compiled_over_ours"] = ratio(best["compiled peer"], best["ours"], key)
        row["peer_over_numpy"] = ratio(best["peer"], best["ours, numpy"], key)
        row["explicit_over_implicit"] = ratio(best["explicit"], best["implicit"], key)
        row["compiled_over_implicit"] = ratio(best["compiled peer"], best["implicit"], key)
        rows.append(row)
    for row in problem.table:
        for key in row["times"]:
            t = row["times"][key]
            comparison = next(c for c in rows if f"{c['level']:g}" == key)
            for name, seconds in (("peer_over_this", comparison["peer_seconds"]),
                                  ("compiled_over_this", comparison["compiled_seconds"])):
                row.setdefault(name, {})[key] = seconds / t if (seconds and t) else None
    return rows


def is_goal_scene(name: str) -> bool:
    """The chains: chain:50 and chain:500 (chain:10 in --quick)."""
    return name.startswith("chain:")


#: The goals: (label, comparison field, target, relation, ours, against); (a), (b) on the chains,
#: (c), (d) issue 22's on its stiff scenes
CHAIN_GOALS = (("(a) numpy path >= best Python-side peer", "peer_over_numpy", PEER_GOAL, ">=", "numpy", "peer"),
               ("(b) best of ours >= 2x best compiled peer", "compiled_over_ours", COMPILED_GOAL, ">=", "ours",
                "compiled"))
STIFF_GOALS = (("(c) best implicit of ours faster than best explicit", "explicit_over_implicit", EXPLICIT_GOAL, ">",
                "implicit", "explicit"),
               ("(d) best implicit of ours <= 1/3 of compiled CVODE", "compiled_over_implicit", CVODE_GOAL, ">=",
                "implicit", "compiled"))


def goals(problems_: list[Problem]) -> list[dict]:
    """The issues' goals, measured at every level: (a), (b) on every chain, (c), (d) on every stiff scene.

    Not where one side did not run (no peers on the large cloth): it would count as met.
    """
    found = []
    for problem in problems_:
        wanted = CHAIN_GOALS if is_goal_scene(problem.name) else STIFF_GOALS if problem.stiff else ()
        ran = {"ours": True, "implicit": True, "explicit": True, "numpy": problem.contest.numpy_path,
               "peer": problem.contest.peers, "compiled": problem.contest.peers}
        for row in problem.comparison:
            key = f"{row['level']:g}"
            for label, field_, target, relation, mine, other in wanted:
                if not (ran[mine] and ran[other]):
                    continue
                value = row[field_]
                if value is not None:
                    met = value > target if relation == ">" else value >= target
                else:  # ours reaching a level the other does not reach within its budget meets the goal
                    met = row[f"best_{mine}"] is not None and row[f"best_{other}"] is None
                found.append(dict(scene=problem.name, goal=f"{label} at {key}", best=row[f"best_{mine}"],
                                  against=row[f"best_{other}"], ratio=value, target=target, relation=relation,
                                  met=bool(met)))
    return found


def goal_summary(measured_goals: list[dict], scene: str) -> str:
    """ "hold at every level", or which goal is missed at which levels."""
    missed = {}
    for goal in measured_goals:
        if goal["scene"] == scene and not goal["met"]:
            label, level = goal["goal"].rsplit(" at ", 1)
            missed.setdefault(label.split(" ", 1)[0], []).append(level)
    if not missed:
        return "hold at every level"
    return "do NOT hold: " + "; ".join(f"{label} at {', '.join(levels)}" for label, levels in missed.items())


# -- plot ---------------------------------------------------------------------------


STYLES = {"ours": "-", "ours, numpy": "-.", "peer": "--", "compiled peer": ":"}  # line style per family


PLOTTED_LEVELS = (1e-2, 1e-4, 1e-6, 1e-8)  # a contestant is drawn if it is its family's best at one of these


#: The README's figure: per scene only ours (compiled) against the peers, each family's best
#: at the levels the table reports (the full figure in docs/ draws every family at more levels).
FEW_FAMILIES, FEW_LEVELS = ("ours", "peer", "compiled peer"), (1e-2, 1e-4, 1e-6)


def plotted(points: list[dict], families=FAMILIES, levels=PLOTTED_LEVELS) -> list[str]:
    """Each family's contestants that are its best at some level of ``levels``, or its most accurate if none reaches one."""
    rows = table(points, levels)
    chosen = []
    for family in families:
        mine = [r for r in rows if r["family"] == family]
        best = [best_of(mine, family, f"{level:g}") for level in levels]
        names = [b["contestant"] for b in best if b is not None]
        if not names and mine:
            finished = [p for p in points if p["family"] == family and "seconds" in p]
            if finished:
                names = [min(finished, key=lambda p: p["max_error"])["contestant"]]
        chosen += list(dict.fromkeys(names))
    return chosen


def plot(problems_: list, path: Path, *, families=FAMILIES, levels=PLOTTED_LEVELS) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    columns = min(3, len(problems_))
    rows = math.ceil(len(problems_) / columns)
    figure, axes = plt.subplots(rows, columns, figsize=(5.2 * columns, 4.2 * rows), squeeze=False)
    # one colour per contestant in every panel (a method keeps its colour from scene to scene)
    drawn_anywhere = list(dict.fromkeys(name for problem in problems_
                                        for name in plotted(problem.points, families, levels)))
    palette = plt.get_cmap("tab20")
    colour = {name: palette(index % 20) for index, name in enumerate(drawn_anywhere)}
    for axis, problem in zip(axes.flat, problems_):
        for contestant in plotted(problem.points, families, levels):
            mine = [p for p in problem.points if p["contestant"] == contestant]
            # errors below 1e-12 are round-off (exact discrete solutions): drawn at the floor
            pts = sorted((p["seconds"], max(p["max_error"], ERROR_FLOOR)) for p in mine
                         if "seconds" in p and p["max_error"] < 1e3)
            if pts:
                axis.loglog([s for s, _ in pts], [e for _, e in pts], STYLES[mine[0]["family"]], marker=".",
                            label=contestant, linewidth=1.2, color=colour[contestant])
        axis.set_ylim(ERROR_FLOOR / 3, 1e2)
        axis.set_title(problem.name, fontsize=9)
        axis.set_xlabel("run time [s]", fontsize=8)
        # a JSON of before the stiff scenes (--replot) names no error_on
        axis.set_ylabel(f"max error of the {getattr(problem, 'error_on', None) or 'state'} over the grid", fontsize=8)
        axis.tick_params(labelsize=7)
        axis.grid(True, which="major", alpha=0.3)
        axis.legend(fontsize=6, loc="best", framealpha=0.7)
    for axis in list(axes.flat)[len(problems_):]:
        axis.axis("off")
    drawn = {"ours": "solid: ours", "ours, numpy": "dash-dotted: ours, numpy path",
             "peer": "dashed: Python-side peers", "compiled peer": "dotted: CVODE on a compiled right-hand side"}
    figure.suptitle("; ".join(drawn[f] for f in families) + " (each family's best at an error of "
                    + ", ".join(f"{level:g}" for level in levels) + ")", fontsize=9)
    figure.tight_layout(rect=(0, 0, 1, 0.97))
    figure.savefig(path, dpi=110)
    plt.close(figure)


def plot_summary(comparison: list[dict], path: Path) -> None:
    """One panel: per scene and error level, how many times faster the best of ours is than the best
    compiled peer (CVODE on a numba right-hand side) at the same maximum error."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenes = list(dict.fromkeys(row["scene"] for row in comparison))
    levels = sorted({row["level"] for row in comparison}, reverse=True)
    ratio = {(row["scene"], row["level"]): row["compiled_over_ours"] for row in comparison}
    winner = {(row["scene"], row["level"]): row["best_ours"] for row in comparison}
    figure, axis = plt.subplots(figsize=(9.5, 4.2))
    width = 0.8 / len(levels)
    colours = plt.get_cmap("viridis")
    for k, level in enumerate(levels):
        xs = [i + (k - (len(levels) - 1) / 2) * width for i in range(len(scenes))]
        values = [ratio.get((scene, level)) or float("nan") for scene in scenes]
        bars = axis.bar(xs, values, width * 0.95, label=f"max error {level:g}", color=colours(0.15 + 0.35 * k))
        axis.bar_label(bars, labels=[f"{v:.1f}" if v == v else "" for v in values], fontsize=7, padding=1)
        # the method of ours that won each bar, written up the bar (the winners are often explicit ones)
        for x, value, scene in zip(xs, values, scenes):
            if value == value and winner.get((scene, level)):
                inside = value >= 5.0  # (a short bar has no room: the name goes above its value)
                axis.text(x, 0.85 if inside else value * 1.25, winner[(scene, level)], rotation=90, ha="center",
                          va="bottom", fontsize=5.5, color="white" if inside and k < len(levels) - 1 else "black")
    axis.axhline(1.0, color="black", linewidth=0.8)
    axis.text(-0.45, 1.04, "1: as fast as the peer", fontsize=7, ha="left", va="bottom")
    axis.set_yscale("log")
    highest = max((v for v in ratio.values() if v), default=1.0)
    axis.set_ylim(0.8, highest * 2.5)  # room above the bars for the legend and the labels
    axis.set_xticks(range(len(scenes)), [scene.replace(", ", ",\n") for scene in scenes], fontsize=8)
    axis.set_ylabel("times faster than compiled CVODE", fontsize=9)
    axis.set_title("stiffspring (best method, compiled) against SUNDIALS CVODE on a compiled right-hand side, "
                   "same max error", fontsize=9)
    axis.legend(fontsize=8, loc="upper left", ncols=len(levels))
    axis.grid(True, axis="y", which="both", alpha=0.3)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def write_figures(problems_: list, comparison: list[dict], out_dir: Path) -> None:
    """The full figure, the README's few-curves figure and the summary panel."""
    plot(problems_, out_dir / "work_precision.png")
    plot(problems_, out_dir / "work_precision_few.png", families=FEW_FAMILIES, levels=FEW_LEVELS)
    plot_summary(comparison, out_dir / "work_precision_summary.png")


# -- main ---------------------------------------------------------------------------


def milliseconds(seconds: float | None) -> str:
    return "-" if seconds is None else format(seconds * 1e3, ".3g")


def times(value: float | None) -> str:
    return "-" if value is None else format(value, ".3g")


def versions() -> dict:
    from importlib import metadata

    return {name: metadata.version(name) for name in ("numpy", "scipy", "numba", "scikit-sundae")}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true",
                        help="a short but real run (small scenes, coarse sweeps, every family)")
    parser.add_argument("--scenes", nargs="+", default=None,
                        help="scene keys (decay particle1 particle2 hanging_chain stiff_particle stiff_cloth; "
                             "large_cloth only when named), names, or chain:N / cloth:W")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--budget", type=float, default=1.0, help="stop a sweep after a run longer than this, s")
    parser.add_argument("--out-dir", type=Path, default=ROOT / "out")
    parser.add_argument("--replot", type=Path, default=None, help="only redraw the PNGs from this JSON")
    args = parser.parse_args(argv)
    if args.replot is not None:
        from types import SimpleNamespace

        saved = json.loads(args.replot.read_text())
        args.out_dir.mkdir(parents=True, exist_ok=True)
        write_figures([SimpleNamespace(name=s["name"], points=s["points"], error_on=s.get("error_on"))
                       for s in saved["scenes"]],
                      saved["comparison"], args.out_dir)
        return 0
    started_all = time.perf_counter()
    found = select(args.scenes, args.quick)
    for problem in found:
        started = time.perf_counter()
        set_layout(problem)
        problem.compiled = compile_scene(problem)
        set_reference(problem)
        prepared = time.perf_counter() - started
        measure(problem, args.repeats, args.budget, args.quick)
        problem.table = table(problem.points)
        problem.comparison = compare(problem)
        print(f"[{problem.name}: reference, layout and compilation {prepared:.1f} s, {len(problem.points)} runs in "
              f"{time.perf_counter() - started:.1f} s]", file=sys.stderr, flush=True)
    measured_goals = goals(found)
    total = time.perf_counter() - started_all
    args.out_dir.mkdir(parents=True, exist_ok=True)
    result = {"machine": machine(), "blas_threads": os.environ.get("OPENBLAS_NUM_THREADS"), "versions": versions(),
              "repeats": args.repeats, "budget": args.budget, "quick": args.quick, "levels": list(LEVELS),
              "total_seconds": total, "goals": measured_goals,
              "comparison": [row for p in found for row in p.comparison],
              "scenes": [dict(name=p.name, t_end=p.t_end, outputs=p.outputs, states=p.size, band=list(p.band),
                              error_on=p.error_on, stiff=p.stiff, contest=p.contest.describe(),
                              reference=p.reference_label,
                              reference_check=p.check_label, reference_discrepancy=p.reference_check,
                              compiled_check=dict(rhs=p.compiled.rhs_discrepancy,
                                                  jacobian=p.compiled.jacobian_discrepancy,
                                                  compile_seconds=p.compiled.compile_seconds),
                              comparison=p.comparison, table=p.table, points=p.points) for p in found]}
    write_json(args.out_dir / "work_precision.json", result)
    write_figures(found, result["comparison"], args.out_dir)

    print(f"machine: {result['machine']}, single-threaded BLAS; time [ms] to reach the max error over the output grid")
    for problem in found:
        note = ("" if problem.reference_check is None
                else f" (reference: {problem.reference_label}, its distance to {problem.check_label}: "
                     f"{problem.reference_check:.1e})")
        print(f"\n## {problem.name}, t_end = {problem.t_end:g} s, {problem.size} states, band {problem.band}, "
              f"error on the {problem.error_on}{note}")
        print(f"{'contestant':<38}{'family':<15}" + "".join(
            f"{'@' + format(level, 'g'):>9}{'peer/x':>9}{'comp/x':>9}" for level in LEVELS))
        for row in problem.table:
            cells = ""
            for level in LEVELS:
                key = f"{level:g}"
                cells += (f"{milliseconds(row['times'][key]):>9}{times(row['peer_over_this'][key]):>9}"
                          f"{times(row['compiled_over_this'][key]):>9}")
            print(f"{row['contestant']:<38}{row['family']:<15}{cells}")
    print("\n## comparison: best of each family, time [ms]; ratios: the peer's time / ours (above 1: ours is faster)")
    print(f"{'scene':<28}{'level':>6}  {'best of ours':<30}{'ms':>8}  {'best of ours, numpy':<34}{'ms':>8}  "
          f"{'best Python-side peer':<22}{'ms':>8}  {'best compiled peer':<36}{'ms':>8}"
          f"{'peer/ours':>11}{'comp/ours':>11}{'peer/numpy':>12}")
    for problem in found:
        for row in problem.comparison:
            print(f"{problem.name:<28}{row['level']:>6g}  {row['best_ours'] or '-':<30}"
                  f"{milliseconds(row['ours_seconds']):>8}  {row['best_numpy'] or '-':<34}"
                  f"{milliseconds(row['numpy_seconds']):>8}  {row['best_peer'] or '-':<22}"
                  f"{milliseconds(row['peer_seconds']):>8}  {row['best_compiled'] or '-':<36}"
                  f"{milliseconds(row['compiled_seconds']):>8}{times(row['peer_over_ours']):>11}"
                  f"{times(row['compiled_over_ours']):>11}{times(row['peer_over_numpy']):>12}")
    print("\n## implicit against explicit: the best of ours of each kind (where the scene has a closed form: "
          "stepwise) and the best compiled CVODE, time [ms]; ratios: theirs / the best implicit")
    print(f"{'scene':<28}{'level':>6}  {'best implicit of ours':<34}{'ms':>8}  {'best explicit of ours':<30}{'ms':>8}  "
          f"{'best compiled CVODE':<36}{'ms':>8}{'expl/impl':>11}{'cvode/impl':>11}")
    for problem in found:
        for row in problem.comparison:
            print(f"{problem.name:<28}{row['level']:>6g}  {row['best_implicit'] or '-':<34}"
                  f"{milliseconds(row['implicit_seconds']):>8}  {row['best_explicit'] or '-':<30}"
                  f"{milliseconds(row['explicit_seconds']):>8}  {row['best_compiled'] or '-':<36}"
                  f"{milliseconds(row['compiled_seconds']):>8}{times(row['explicit_over_implicit']):>11}"
                  f"{times(row['compiled_over_implicit']):>11}")
    print("\n## goals")
    for goal in measured_goals:
        print(f"{goal['scene']:<15} {goal['goal']:<64} {goal['best'] or '-':<30} ratio {times(goal['ratio']):>7} "
              f"({goal['relation']} {goal['target']:g})  {'met' if goal['met'] else 'NOT met'}")
    for problem in found:
        if problem.stiff:
            print(f"{problem.name}: issue 22's goals {goal_summary(measured_goals, problem.name)}")
    print(f"\ntotal {total:.0f} s; written: {args.out_dir / 'work_precision.json'}, "
          f"{args.out_dir / 'work_precision.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
