"""Extrapolated linearly implicit Euler (Deuflhard; SEULEX in Hairer and Wanner II, IV.9).

A macro step ``H`` evaluates the Jacobian once, at its start. Row ``j`` of
the table takes ``n_j = j`` (the harmonic sequence) linearly implicit Euler
substeps of ``H / n_j`` with that frozen Jacobian,

    (I - (H / n_j) J) D_i = (H / n_j) f(y_i),   y_{i+1} = y_i + D_i,

one factorization per row (:mod:`integrator.methods.core`). With a fixed
``J`` this is a one-step method with an asymptotic expansion in powers of
``H / n_j`` (whatever ``J`` is: the orders hold with the definite spring
Jacobian too), so Aitken-Neville in ``h``,

    T_{j,l+1} = T_{j,l} + (T_{j,l} - T_{j-1,l}) / (n_j / n_{j-l} - 1),

gives ``T_kk`` of order ``k`` and the estimate ``T_kk - T_{k,k-1}`` (the local
error of order ``k - 1``). ``T_11`` is Baraff's linearized implicit Euler.

Two modes:

* fixed (no tolerance): ``T_KK`` at the order ``K`` given (default
  :data:`FIXED_ORDER` = 2, the highest order whose ``T_KK`` is A-stable; see
  Stability). A macro step whose last table correction ``|T_KK - T_K,K-1|``
  exceeds its whole change ``|T_KK - y0|``, or that fails the stability
  check, is outside the extrapolation's asymptotic range (an unguarded
  prototype of this method returned errors of 1e14 there): it is redone as
  two halves, recursively, by the executor, and counted in its rejected steps. Neither
  can happen on a linear problem, where the step is exactly its (derived)
  linear map;
* adaptive (an error norm given): SEULEX's order and step control, columns 2
  to :data:`MAX_ORDER`, starting at :data:`FIRST_COLUMN`, by
  :class:`ExtrapolationController`.

The stability check (SEULEX's): on the first row with two substeps, the
simplified-Newton correction of the first substep,
``(I - dt J)^-1 (dt f(y_1) - D_0)``, must not exceed ``D_0``; when it does,
the frozen Jacobian does not describe the step and the step is rejected.

Stability: ``T_22`` is A- and L-stable; from ``T_33`` on the methods are
A(alpha)-stable with ``alpha`` about 89.7 degrees and ``R(-inf) = 0``: on the
imaginary axis ``|R|`` exceeds 1 slightly (at most 1.0016 for ``T_33``,
1.0048 for ``T_44``, 1.013 for ``T_88``, near ``|h w|`` of 0.6-4; no
``T_jk`` with ``k >= 3`` and ``j <= 10`` does better), so undamped oscillations
at those steps grow (``T_44``: 0.36% per step at ``h w = 1``). That is why the
fixed mode defaults to order 2: a stiff undamped spring at a fixed step must
not gain energy. With a tolerance the growth is an error the estimate sees,
and the controller keeps it below the tolerance.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from .control import Decision, StepProposal
from ..errors import StepFailure
from .core import linearize
from .base import MAX_HALVINGS, Method, StepResult, StepStats

#: The order (number of rows) of the fixed mode: T_22, A- and L-stable.
FIXED_ORDER = 2
#: Highest column of the adaptive mode (and of the fixed mode).
MAX_ORDER = 8
#: The column the adaptive mode starts with (then the controller moves it).
FIRST_COLUMN = 4
#: Work of one macro step, in force evaluations, for the order choice: the
#: Jacobian evaluation, each row's factorization, each substep (a force
#: evaluation and a solve), measured on chain:50 in Python.
JACOBIAN_WORK, FACTORIZATION_WORK, SUBSTEP_WORK = 3.0, 1.5, 2.0


def table_work_factor(columns: int) -> float:
    """The :attr:`~integrator.methods.base.Method.work_factor` of a table of ``columns`` rows: its ``K (K + 1) / 2``
    substeps at half a solve's price each (the rows share one Jacobian); one row is implicit Euler's step."""
    return 0.25 * columns * (columns + 1) if columns > 1 else 1.0


def substeps_of_row(j: int) -> int:
    """The harmonic sequence ``n_j = j``."""
    return j


class ExtrapolationOutcome(NamedTuple):
    """What an adaptive macro step tells its controller.

    ``errors[c]`` is the scaled estimate of column ``c + 2``; ``column`` the
    accepted column (0: rejected); ``unstable``: the stability check failed.
    """

    target: int
    column: int
    errors: tuple
    unstable: bool = False


class ExtrapolatedEuler(Method):
    """Extrapolated linearly implicit Euler; see the module docstring.

    Parameters
    ----------
    order : int
        Fixed mode: the order ``K`` (rows) of every macro step, 1 to
        :data:`MAX_ORDER`. (The adaptive mode chooses its own.)
    """

    name = "extrapolated_euler"
    l_stable = True
    a_stable = False
    stability = ("T_22 A- and L-stable; higher orders A(89.7 deg)-stable with R(-inf) = 0 "
                 "(|R| <= 1.013 on the imaginary axis)")

    def __init__(self, order: int = FIXED_ORDER):
        if isinstance(order, bool) or not isinstance(order, int) or not 1 <= order <= MAX_ORDER:
            raise ValueError(f"`order` of the extrapolated Euler must be an integer 1..{MAX_ORDER}, got {order!r}.")
        self.order = order
        self.error_order = max(order - 1, 1)

    def parameters(self):
        return (self.order,)

    @property
    def work_factor(self) -> float:
        """The table's ``K (K + 1) / 2`` substeps, half a solve's price each: its rows share one
        Jacobian (see :attr:`Method.work_factor`; the adaptive mode: :attr:`adaptive_work_factor`)."""
        return table_work_factor(self.order)

    #: The column an adaptive trial is priced at: its order control moves between columns 2 and 8,
    #: higher at tighter tolerances (issue 26: priced at the fixed order's column 2, a trial on chain:20
    #: cost 2-3x its price; priced at column 3, at tolerance 1e-10 on chain:20 and chain:200 a unit
    #: still cost 5.7-6.0 us against 0.7-1.5 for the other adaptive methods, benchmarks/work_units.py).
    ADAPTIVE_PRICE_COLUMN = 5

    @property
    def adaptive_work_factor(self) -> float:
        """An adaptive trial priced at column :data:`ADAPTIVE_PRICE_COLUMN`'s table (see :attr:`work_factor`)."""
        return table_work_factor(self.ADAPTIVE_PRICE_COLUMN)

    @property
    def controller(self):
        return ExtrapolationController()

    compiled = True
    linearized = True
    kernel_family = "extrapolation"

    def kernel_coefficients(self, kernels):
        """The method as the kernels' :class:`~integrator.kernels.data.ExtrapolationSettings`."""
        return kernels.ExtrapolationSettings(order=self.order, max_order=MAX_ORDER, first_column=FIRST_COLUMN,
                                             jacobian_work=JACOBIAN_WORK, factorization_work=FACTORIZATION_WORK,
                                             substep_work=SUBSTEP_WORK)

    def compiled_interval(self, kernels, scene, layout):
        call = kernels.halving_interval.prepared(max_halvings=MAX_HALVINGS, scene=scene, layout=layout,
                                                 extrapolation=self.compiled_coefficients(kernels))

        def run(y, steps, h, drag):
            # (the kernel does not tell a macro step at rest: the path stays the compiled one)
            status, done, rejected, _ = call(y, steps, h, drag)
            return status, done, rejected, False
        return run

    # -- one row of the table ------------------------------------------------------
    def _row(self, lin, H: float, j: int, norm_scale: np.ndarray | None):
        """``T_j1``: ``n_j`` substeps of ``H / n_j``; None when the stability check fails.

        ``norm_scale``: when given, the stability check is made on this row.
        """
        n = substeps_of_row(j)
        dt = H / n
        y = lin.y0
        rate = lin.rate0
        first = None
        for i in range(n):
            if i:
                rate = lin.rate(y)
            delta = lin.solve(dt * rate, dt)
            if i == 0:
                first = delta
            elif i == 1 and norm_scale is not None:
                correction = delta - lin.solve(lin.weight(first), dt)
                size = float(np.max(np.abs(first) / norm_scale))
                if size > 0 and float(np.max(np.abs(correction) / norm_scale)) > size:
                    return None
            y = y + delta
        return y

    @staticmethod
    def extrapolate(previous: list, row: np.ndarray, j: int) -> list:
        """Row ``j`` of the Aitken-Neville table from row ``j - 1`` and ``T_j1``."""
        current = [row]
        for column in range(1, j):
            # 1 / (n_j / n_{j-l} - 1) = n_{j-l} / (n_j - n_{j-l}), in integers: exact for any number type
            lower = substeps_of_row(j - column)
            current.append(current[column - 1] + (current[column - 1] - previous[column - 1]) * lower
                           / (substeps_of_row(j) - lower))
        return current

    # -- the step -------------------------------------------------------------------
    def step(self, dynamics, state, h, memory=None, *, solver=None, error_norm=None) -> StepResult:
        if error_norm is None:
            return self._fixed(dynamics, state, h, solver)
        target = FIRST_COLUMN if memory is None else int(memory)
        return self._adaptive(dynamics, state, h, max(2, min(MAX_ORDER, target)), solver, error_norm)

    def _fixed(self, dynamics, state, h, solver) -> StepResult:
        lin = linearize(dynamics, state, solver)
        y0 = lin.y0
        scale = 1.0 + np.abs(y0)
        table = []
        diverged = False
        for j in range(1, self.order + 1):
            row = self._row(lin, h, j, scale if j == 2 else None)
            if row is None:
                diverged = True
                break
            table = self.extrapolate(table, row, j)
        if not diverged and self.order >= 2:
            # the table's last correction larger than the whole step's change: the rows
            # disagree more than they move, outside any asymptotic range (on a linear
            # problem the method is its stable rational map and this never happens)
            with np.errstate(over="ignore", invalid="ignore"):
                correction = float(np.max(np.abs(table[-1] - table[-2]) / scale))
                change = float(np.max(np.abs(table[-1] - y0) / scale))
            diverged = not (math.isfinite(correction) and math.isfinite(change) and correction <= change)
        if diverged:  # (the executor redoes the step in halves)
            raise StepFailure(f"extrapolated Euler (order {self.order}) diverges at the macro step {h:g} s: the "
                              "scene is too stiff or nonlinear for a frozen Jacobian over it",
                              linear_iterations=lin.linear_iterations)
        return StepResult(lin.unpack(table[-1]), lin.stats())

    def _adaptive(self, dynamics, state, H, target, solver, error_norm) -> StepResult:
        lin = linearize(dynamics, state, solver)
        y0 = lin.y0
        last = min(target + 1, MAX_ORDER)
        table, errors = [], []
        for j in range(1, last + 1):
            row = self._row(lin, H, j, 1.0 + np.abs(y0) if j == 2 else None)
            if row is None:
                return self._rejected(state, lin, target, errors, unstable=True)
            table = self.extrapolate(table, row, j)
            if j < 2:
                continue
            err = error_norm(table[-1] - table[-2], y0, table[-1])
            errors.append(err)
            if j < target - 1:
                continue
            if err <= 1.0:
                outcome = ExtrapolationOutcome(target, j, tuple(errors))
                return StepResult(lin.unpack(table[-1]), lin.stats(),
                                  err, outcome)
            # convergence monitor: the estimate falls by about n_{j+1} per column, so an
            # estimate this far above the tolerance will not converge by the last row
            if j == target - 1 and err > substeps_of_row(target) * substeps_of_row(target + 1):
                break
            if j == target and err > substeps_of_row(target + 1):
                break
        return self._rejected(state, lin, target, errors)

    @staticmethod
    def _rejected(state, lin, target, errors, *, unstable=False) -> StepResult:
        outcome = ExtrapolationOutcome(target, 0, tuple(errors), unstable)
        return StepResult(state, lin.stats(), math.inf, outcome)

    # -- linear problems -------------------------------------------------------------
    def linear_increment(self, h, A):
        """``Psi`` of ``T_KK`` on ``y' = A y + w``: row ``j`` is ``(h/n_j) sum_{i=1..n_j} (I - (h/n_j) A)^-i``,
        combined by the same Aitken-Neville recurrence (it is affine, its weights sum to 1)."""
        A = np.asarray(A)
        identity = np.eye(A.shape[0], dtype=A.dtype)
        table = []
        for j in range(1, self.order + 1):
            n = substeps_of_row(j)
            dt = h / n
            inverse = np.linalg.inv(identity - dt * A)
            power, row = identity, np.zeros_like(identity)
            for _ in range(n):
                power = power @ inverse
                row = row + dt * power
            table = self.extrapolate(table, row, j)
        return table[-1]


class ExtrapolationController:
    """SEULEX's order and step-size control (Hairer and Wanner II, IV.9; I, II.9 for ODEX).

    For each column ``c`` with an estimate ``err_c`` the step that would
    have met the tolerance is ``H_c = H * clip(0.9 err_c^(-1/c), 0.2, 4)``, and
    the work per unit time ``W_c = A_c / H_c`` with ``A_c`` the work of rows
    ``1..c`` (:data:`JACOBIAN_WORK` and co). The next column is the cheapest
    per unit time among the accepted one and its neighbours (one lower when
    ``W_{c-1} < 0.8 W_c``, one higher when ``W_c < 0.9 W_{c-1}``, then with
    ``H_{c+1} = H_c A_{c+1} / A_c``); after a rejection neither the column
    nor the step may grow. A failed stability check halves the step.
    """

    SAFETY, SHRINK_MAX, GROWTH_MAX = 0.9, 0.2, 4.0

    def __repr__(self) -> str:
        return "ExtrapolationController()"

    @staticmethod
    def work(column: int) -> float:
        """``A_c``: the work of rows 1..c of a macro step, in force evaluations."""
        rows = range(1, column + 1)
        return JACOBIAN_WORK + sum(FACTORIZATION_WORK + substeps_of_row(j) * SUBSTEP_WORK for j in rows)

    def _steps(self, H: float, errors: tuple) -> dict:
        steps = {}
        for index, err in enumerate(errors):
            column = index + 2
            if err == 0.0:
                factor = self.GROWTH_MAX
            elif not math.isfinite(err):
                factor = self.SHRINK_MAX
            else:
                factor = min(self.GROWTH_MAX, max(self.SHRINK_MAX, self.SAFETY * err ** (-1.0 / column)))
            steps[column] = H * factor
        return steps

    def decide(self, H: float, result: StepResult, previous: StepProposal, after_rejection: bool) -> Decision:
        outcome: ExtrapolationOutcome = result.memory
        if outcome.unstable or not outcome.errors:
            return Decision(False, StepProposal(0.5 * H, outcome.target, 0.0))
        steps = self._steps(H, outcome.errors)
        # (a step of 5e-324 s shrunk by the controller underflows to 0: infinitely dear, never chosen)
        per_time = {c: self.work(c) / step if step > 0 else math.inf for c, step in steps.items()}
        accepted = outcome.column > 0
        column = outcome.column if accepted else min(outcome.target, max(steps))
        choice = column
        if choice - 1 in per_time and per_time[choice - 1] < 0.8 * per_time[choice]:
            choice -= 1
        elif (accepted and not after_rejection and choice + 1 <= MAX_ORDER
              and (choice - 1 not in per_time or per_time[choice] < 0.9 * per_time[choice - 1])):
            proposal = StepProposal(steps[choice] * self.work(choice + 1) / self.work(choice), choice + 1, 0.0)
            return Decision(True, proposal)
        step = steps[choice]
        if after_rejection or not accepted:
            step = min(step, H)
            choice = min(choice, outcome.target)
        return Decision(accepted, StepProposal(step, max(2, choice), 0.0))
