"""The ``rd`` method: curves chosen from the rate–distortion table, refitted so the channels
cancel each other's joint error, in passes with joints weighted by their previous error."""


from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from gateway.compress.balance import (
    ChannelJacobian,
    joint_weights,
)
from gateway.compress.bspline import SingularFit
from gateway.compress.candidates import (
    BandedFit,
    Basis,
    normal_band,
)
from gateway.compress.compressor import ClipCompressor, CompressResult
from gateway.compress.fixed import Job, finish, start_tau
from gateway.compress.methods import CompressionError
from gateway.compress.predictive import (
    MAX_CORRECTION,
)
from gateway.compress.spline import (
    ChannelCurve,
    best_predictor,
    least_squares,
    quantise,
)

#: Gauss–Seidel sweeps of ``rd``'s error-compensating refit: more sweeps lower the error, each
#: is cheap.
COMPENSATION_SWEEPS = 8
#: The last sweeps of that refit descend: a channel keeps its new integers only where they
#: lower the (linearised, joint-weighted) squared joint error; the first sweeps explore (all
#: kept).  Descending in every sweep was worse (docs/tuning.md).
DESCENT_SWEEPS = 2
#: ``rd``'s refit loop stops at a refitted file this close below the size target (the last
#: pass: its file is the answer) …
REFIT_FILL = 0.99
#: … and, in the passes before the last (they only set the next pass's joint weights), this
#: close: a further refit round there buys nothing the last pass keeps.
EARLY_PASS_FILL = 0.98
#: Rounds of ``rd``'s refit loop at most (refit, size check, a smaller budget).
REFIT_ROUNDS = 6
#: The first guess at the rate the refit adds (file bytes after ÷ before it), used until a
#: refit of the clip was measured; later passes use the rate their previous pass measured.
REFIT_GROWTH = 1.02
#: Allocation passes of balanced ``rd`` (the first on RMS leverage, each next one with joints
#: weighted by the inverse of the previous pass's per-joint error).
PASSES = 3
#: ``rd`` at an error bound: refitted tries in its last pass at most (each one choice from
#: the pass's table, one refit and one forward kinematics) …
BOUND_TRIES = 4
#: … stopping at an RMSE within this fraction below the bound (the ratio moves about as
#: much) …
BOUND_SLACK = 0.01
#: … aimed on a line of this ``d log RMSE / d log budget`` until two tries measure it
#: (17_10 at 0.5 cm: −2.0 to −2.3).
BOUND_SLOPE = -2.0
#: ``rd`` at an error bound tabulates at this many times the fixed curves' ``τ`` for the
#: bound: about the ``τ`` of the refitted file's size (at 0.5 cm, 2.7–3.6× on 17_10, 85_12,
#: 60_01 and 85_14; the table's levels and steps lie around its ``τ``) …
BOUND_TAU = 4.0
#: … and tries the refitted choice first at this fraction of the plain choice's bytes (the
#: whole gain at 0.5 cm is about 0.7, less in the first pass, whose joints are not weighted
#: yet: at 0.72 it gave 0.596 cm on 17_10).
BOUND_GAIN = 0.8


@dataclass
class RefitMemory:
    """What ``rd``'s error-compensating refit learned in one :func:`rd_curves` call, for the
    next (balanced ``rd`` calls it once per pass, with new weights): the rate the last refit
    added (file bytes after ÷ before it; similar from pass to pass, so a pass can start at the
    budget that leaves room for it instead of at the target, and fit at once), the
    B-spline bases of the knot sets met (they do not depend on the weights; evenly spaced
    sets are shared by many channels), and the per-joint errors of the curves last returned
    (None when not measured)."""

    growth: float = REFIT_GROWTH
    bases: dict = field(default_factory=dict)
    errors: np.ndarray | None = None

    def basis(self, frames: int, curve: ChannelCurve, comp: ClipCompressor | None = None
              ) -> Basis:
        """The basis of ``curve``'s knots on ``frames`` frames (built once; evenly spaced
        knots: ``comp``'s own, which its table tabulated on, when given)."""
        if comp is not None and curve.uniform and frames == comp.frames:
            return comp.uniform_basis(len(curve.knots), curve.degree)
        key = (frames, curve.degree, np.asarray(curve.knots, dtype=np.int64).tobytes())
        hit = self.bases.get(key)
        if hit is None:
            hit = self.bases[key] = Basis(frames, curve.knots, curve.degree)
        return hit

def rd_curves(comp: ClipCompressor, tau: float, size: int | None, max_error_cm: float | None,
              progress=None, jacobian: np.ndarray | ChannelJacobian | None = None,
              joint_weights=None, near: list[ChannelCurve] | None = None,
              memory: RefitMemory | None = None, fill: float = REFIT_FILL
              ) -> list[ChannelCurve] | None:
    """``rd``'s equal-slope choice for a file size or an error bound; None when no choice fits
    (a clip too short: the fixed curves do).  With a ``jacobian`` (size targets only) the
    chosen curves are refitted root first to cancel their ancestors' joint error
    (:func:`compensated_curves`), the choice shrunk until the refitted file fits; the first
    choice is made at the budget ``memory`` suggests (see :class:`RefitMemory`, which this
    updates).  ``near``: the previous pass's curves (``ClipCompressor.rd_options`` tabulates
    around them)."""
    table = comp.rd_options(tau, near=near)
    memory = RefitMemory() if memory is None else memory
    memory.errors = None
    try:
        if max_error_cm is not None:
            return comp.rd_for_error(table, max_error_cm, progress=progress)
        if jacobian is None:
            return comp.rd_for_size(table, size)
        budget = min(size, int(size / memory.growth))
        try:
            curves = comp.rd_for_size(table, budget)
        except CompressionError:
            budget = size  # a budget below the target may be out of reach where it is not
            curves = comp.rd_for_size(table, budget)
    except CompressionError:
        return None
    if not isinstance(jacobian, ChannelJacobian):
        jacobian = ChannelJacobian.of(jacobian)
    # the choice as allocated fits: it is the answer should no refit fit (the refit lowers
    # the error by a quarter or more at the table ratios, so a refit that fits is not
    # measured against it: that would cost a forward kinematics per pass)
    best, best_error = curves, math.inf
    systems: dict = {}  # the weights are fixed here: a knot set's factored system serves again
    for _ in range(REFIT_ROUNDS):
        shaped, values = refitted_curves(comp, curves, jacobian, joint_weights=joint_weights,
                                         systems=systems, memory=memory, bands=table.band)
        actual = comp.coded_size(shaped, size)
        # (the choice's size as rd_for_size measured it: from the coder's cache near budget)
        memory.growth = actual / comp.coded_size(curves, budget)
        if actual <= size:
            errors = comp.joint_errors(values)
            if float(errors.mean()) < best_error:
                best, best_error, memory.errors = shaped, float(errors.mean()), errors
            if actual >= fill * size:
                break
        # the refit costs a little rate: ask the allocation for that much less (a little
        # below when over: the choice's own size times the growth overshot, so this budget
        # lies below it and the allocation moves on)
        budget = int(size / memory.growth * (0.998 if actual > size else 1.0))
        try:
            curves = comp.rd_for_size(table, budget)
        except CompressionError:
            break
    return best

def compensated_curves(comp: ClipCompressor, curves: list[ChannelCurve],
                       jacobian: np.ndarray | ChannelJacobian,
                       sweeps: int = COMPENSATION_SWEEPS, joint_weights=None,
                       systems: dict | None = None) -> list[ChannelCurve]:
    """The curves refitted (same knots and steps) so that the channels together cancel each
    other's joint error: Gauss–Seidel sweeps in skeleton order, each channel refitted to its
    own values plus the correction that best cancels (linearised, at most
    ``predictive.MAX_CORRECTION`` steps) the joint error all the other channels leave.
    ``jacobian`` is a ``position_jacobian`` or a
    :class:`ChannelJacobian` of it (whose joint weights ``joint_weights`` then replaces);
    each channel's least-squares system is factored once for all sweeps (and kept in
    ``systems``, ``{(channel, degree, knots): fit}``, for calls with the same weights), and
    the sweeps stop at a fixed point (no quantised coefficient moved).  In the last
    ``DESCENT_SWEEPS`` sweeps a channel's refit is kept only where it lowers the joint-weighted
    squared joint error (linearised): the quantised least-squares fit to the target need not,
    and without the descent channels flip back and forth between sweeps, so the sweeps would
    end wherever the last one left them (docs/tuning.md)."""
    if not isinstance(jacobian, ChannelJacobian):
        jacobian = ChannelJacobian.of(jacobian)
    return refitted_curves(comp, curves, jacobian, sweeps, joint_weights, systems)[0]

def refitted_curves(comp: ClipCompressor, curves: list[ChannelCurve], jacobian: ChannelJacobian,
                    sweeps: int = COMPENSATION_SWEEPS, joint_weights=None,
                    systems: dict | None = None, memory: RefitMemory | None = None,
                    bands: Callable[[int, np.ndarray], np.ndarray | None] | None = None
                    ) -> tuple[list[ChannelCurve], np.ndarray]:
    """:func:`compensated_curves` and the refitted curves' decoded values ``(frames,
    coded)`` (``memory`` keeps the bases between calls; ``bands``: see
    :func:`refit_systems`)."""
    memory = RefitMemory() if memory is None else memory
    jacobian.use_weights(joint_weights)
    systems = {} if systems is None else systems
    fits = refit_systems(comp, curves, systems, memory, bands)
    # channel rows (coded, frames): each channel's frames lie together
    coded = np.ascontiguousarray(comp.coded.T)
    values = np.empty((len(curves), comp.frames))
    for c, curve in enumerate(curves):
        if c not in fits:  # a refitted channel's first values come from its first refit
            values[c] = memory.basis(comp.frames, curve, comp).evaluate(
                curve.coefficients * curve.step)
    integers = [c.coefficients for c in curves]
    # the first sweep goes root first and sees only the channels already refitted (each one
    # cancels what its ancestors left); later sweeps see every other channel
    error = jacobian.zero_error()
    for sweep in range(sweeps):
        moved = False
        for c, curve in enumerate(curves):
            if sweep and c not in fits:
                continue  # not refitted: its change is in the error already, whole
            x = coded[c]
            own = values[c] - x if sweep else None
            if c in fits:
                cross = jacobian.cross(c, error)
                target = x + jacobian.correction(c, error, own, MAX_CORRECTION * curve.step,
                                                 cross)
                fit = fits[c]
                if fit is None:
                    q = quantise(least_squares(target, curve.knots, comp.weights[:, c]),
                                 curve.step)
                    new = memory.basis(comp.frames, curve, comp).evaluate(q * curve.step)
                else:
                    q = quantise(fit.solve(target), curve.step)
                    new = fit.basis.evaluate(q * curve.step)
                if (sweep and sweep >= sweeps - DESCENT_SWEEPS
                        and jacobian.gain(c, cross, new - values[c]) >= 0.0):
                    # rounding can make the refit worse than what the channel has: in the last
                    # sweeps it is kept only where it lowers the joint error (linearised)
                    continue
                moved = moved or not np.array_equal(q, integers[c])
                integers[c] = q
                values[c] = new
            change = values[c] - x
            jacobian.add(c, error, change if own is None else change - own)
        if sweep and not moved:
            break  # no integer moved: every further sweep would repeat this one exactly
    return [c if q is c.coefficients else
            ChannelCurve(c.degree, c.knots, c.step, q, best_predictor(q), c.uniform)
            for c, q in zip(curves, integers, strict=True)], values.T

def refit_systems(comp: ClipCompressor, curves: list[ChannelCurve], systems: dict,
                  memory: RefitMemory,
                  bands: Callable[[int, np.ndarray], np.ndarray | None] | None = None
                  ) -> dict[int, BandedFit | None]:
    """The factored least-squares system of every channel the refit moves (more coefficients
    than one polynomial piece): ``{channel: fit}``, None where normal equations are too
    ill-conditioned (FITPACK's own solver then refits).  ``systems`` keeps them for calls with
    the same weights, ``{(channel, degree, knots): fit}``; the channels new to it that share a
    knot set have their normal equations assembled together, but for those ``bands(channel,
    knots)`` has at hand already (``RDTable.band``: the same sums, assembled while
    tabulating under the same weights)."""
    fits: dict[int, BandedFit | None] = {}
    new: dict[tuple, list[int]] = {}
    keys = {}
    for c, curve in enumerate(curves):
        if curve.degree and len(curve.coefficients) > curve.degree + 1:
            keys[c] = (c, curve.degree, np.asarray(curve.knots).tobytes())
            if keys[c] not in systems:
                new.setdefault(keys[c][1:], []).append(c)
    for channels in new.values():
        basis = memory.basis(comp.frames, curves[channels[0]], comp)
        kept = [None if bands is None else bands(c, curves[c].knots) for c in channels]
        rest = [c for c, b in zip(channels, kept, strict=True) if b is None]
        # (a channel's band is its own column's sums: the same whichever channels share it)
        band = normal_band(basis, comp.weights[:, rest]) if rest else None
        rows = iter(range(len(rest)))
        for c, b in zip(channels, kept, strict=True):
            systems[keys[c]] = refit_system(comp, c, basis,
                                            band[..., next(rows)] if b is None else b)
    for c, key in keys.items():
        fits[c] = systems[key]
    return fits

def refit_system(comp: ClipCompressor, c: int, basis: Basis, band: np.ndarray | None = None
                 ) -> BandedFit | None:
    """Channel ``c``'s weighted least-squares system on ``basis``, factored (``band``: its
    normal equations when assembled already); None when it is too ill-conditioned for normal
    equations (FITPACK's own solver then refits)."""
    try:
        fit = BandedFit(basis, comp.weights[:, c], band)
    except SingularFit:
        return None
    return fit if fit.conditioned else None

def rd_balanced(comp: ClipCompressor, tau: float, size: int | None, max_error_cm: float | None,
                balance: bool = True, progress=None) -> list[ChannelCurve] | None:
    """``rd`` with error-balanced fit weights (``balance``): a first allocation on the
    root-mean-square leverage over joints, then ``PASSES − 1`` more with joints weighted by the
    inverse of the previous pass's per-joint error (and the error-compensating refit for size
    targets); the best pass is kept (smaller error at a size, smaller file at an error bound).
    On 17_10 at 62:1, without the refit, two passes took the RMSE from 2.006 cm (mean
    leverage, one pass) to 1.83 cm; with it, three passes give 1.33 cm (two: 1.38)."""
    if not balance:
        return rd_curves(comp, tau, size, max_error_cm, progress)
    jacobian = ChannelJacobian.of_motion(comp.coded_skeleton, comp.channels,
                                         comp.skeleton.real_joints, fast=comp.fast)
    best, best_key = None, None
    weights, curves = None, None
    memory = RefitMemory()  # what one pass's refit loop learned serves the next
    for k in range(PASSES):
        if progress:
            progress(k, PASSES)  # the passes are the steps a size target's bar can show
        # later passes refit on the knots the first pass's FITPACK runs placed: only the weights
        # change between passes, and knot placement is most of the time
        comp.use_leverage(jacobian.balanced_leverage(weights), keep_knots=k > 0)
        curves = rd_curves(comp, tau, size, max_error_cm, progress, jacobian, weights,
                           near=curves, memory=memory,
                           fill=REFIT_FILL if k == PASSES - 1 else EARLY_PASS_FILL)
        if curves is None:
            return best
        # one forward kinematics for both: the distortion is the mean of the joints' errors
        errors = (memory.errors if memory.errors is not None
                  else comp.joint_errors(comp.values(curves)))
        key = len(comp.encode(curves)) if max_error_cm is not None else float(errors.mean())
        if best_key is None or key < best_key:
            best, best_key = curves, key
        weights = joint_weights(errors)
    if progress:
        progress(PASSES, PASSES)
    return best


def rd_for_bound(comp: ClipCompressor, tau: float, max_error_cm: float, progress=None
                 ) -> list[ChannelCurve] | None:
    """Balanced ``rd`` at an error bound: the smallest file whose RMSE stays within
    ``max_error_cm``, the error-compensating refit included (it lowers the error by a third
    or more at a size, so the bound is met by a much smaller refitted file).

    ``tau`` is the fixed curves' for the bound; the passes tabulate at ``BOUND_TAU`` times
    it, about the refitted file's own (the table's levels and steps lie around its ``τ``),
    and each pass's one table serves all of that pass's tries: a try is the choice at one
    budget, refitted, and its RMSE measured.  On the first table, the plain equal-slope
    choice at the bound (:meth:`~gateway.compress.rdtable.RDTabulation.rd_for_error`) sets
    the first budget (``BOUND_GAIN`` of its bytes) and is the answer should no refitted
    choice meet the bound.  A pass tries one budget (the last pass up to ``BOUND_TRIES``),
    aimed at the bound (:func:`_next_budget`), and sets the next pass's joint weights from
    its try nearest the bound.  Of every try within the bound, the smallest file is kept.
    None when no choice fits (a clip too short, or the table's finest choice misses the
    bound: the fixed curves at ``tau`` do)."""
    jacobian = ChannelJacobian.of_motion(comp.coded_skeleton, comp.channels,
                                         comp.skeleton.real_joints, fast=comp.fast)
    tau *= BOUND_TAU
    memory = RefitMemory()
    best = start = None
    slope = BOUND_SLOPE
    weights, curves = None, None
    aim = math.log(max_error_cm * (1.0 - 0.5 * BOUND_SLACK))
    for k in range(PASSES):
        if progress:
            progress(k, PASSES)
        comp.use_leverage(jacobian.balanced_leverage(weights), keep_knots=k > 0)
        table = comp.rd_options(tau, near=curves)
        if best is None:
            try:
                plain = comp.rd_for_error(table, max_error_cm)
            except CompressionError:
                return None
            # (the tries are compared by estimated bytes: the coder runs once, on the answer)
            size = comp.estimated_size(plain)
            met = comp.distortion(comp.values(plain)) * comp.unit_cm <= max_error_cm
            best = (size, plain) if met else (math.inf, None)
            # (log budget bytes, log RMSE cm): where the next try starts from (the first:
            # the plain choice at the gain the refit is expected to make)
            start = (math.log(max(size * BOUND_GAIN, 1.0)), math.log(max_error_cm))
        systems: dict = {}  # one pass's weights: a knot set's factored system serves again
        nearest = None  # (|log RMSE − aim|, curves, per-joint errors) of this pass's tries
        tries: list[tuple[float, float]] = []  # this pass's (log budget, log RMSE)
        for _ in range(BOUND_TRIES if k == PASSES - 1 else 1):
            budget, slope = _next_budget(tries, aim, start, slope)
            if budget is None:
                break
            try:
                chosen = comp.rd_for_size(table, max(int(budget), 1))
            except CompressionError:
                tries.append((math.log(budget), math.inf))
                continue
            shaped, values = refitted_curves(comp, chosen, jacobian, joint_weights=weights,
                                             systems=systems, memory=memory,
                                             bands=table.band)
            errors = comp.joint_errors(values)
            error_cm = float(errors.mean()) * comp.unit_cm
            tries.append((math.log(budget), math.log(max(error_cm, 1e-12))))
            if error_cm <= max_error_cm:
                size = comp.estimated_size(shaped)
                if size < best[0]:
                    best = (size, shaped)
            gap = abs(tries[-1][1] - aim)
            if nearest is None or gap < nearest[0]:
                nearest, start = (gap, shaped, errors), tries[-1]
            if max_error_cm * (1.0 - BOUND_SLACK) <= error_cm <= max_error_cm:
                break
        if nearest is None:
            break
        curves, weights = nearest[1], joint_weights(nearest[2])
    if progress:
        progress(PASSES, PASSES)
    return best[1]


def _next_budget(tries: list[tuple[float, float]], aim: float, start: tuple[float, float],
                 slope: float) -> tuple[float | None, float]:
    """The budget (bytes) of :func:`rd_for_bound`'s next try in a pass, and the slope used
    (``d log RMSE / d log budget``, kept within 0.5–2× ``BOUND_SLOPE``): once this pass's
    ``tries`` (log budget, log RMSE) lie on both sides of the ``aim``, regula falsi between
    the nearest on either side (kept off their ends; the RMSE is a staircase in the budget);
    before, a step on the line through the two nearest the aim, or through the one try (or,
    before any, the previous pass's ``start``) at ``slope``.  None when the bracket is
    closed (under half a percent)."""
    finite = [t for t in tries if math.isfinite(t[1])]
    if tries and not finite:
        return math.exp(tries[-1][0]) * 2.0, slope  # out of reach: more bytes
    within = [t for t in finite if t[1] <= aim]  # enough bytes: the RMSE meets the aim
    beyond = [t for t in tries if t[1] > aim]
    if within and beyond:
        (xa, ya), (xb, yb) = max(beyond), min(within)
        if xb - xa < 0.005:
            return None, slope
        x = xa + (aim - ya) * (xb - xa) / (yb - ya) if math.isfinite(ya) else 0.5 * (xa + xb)
        return math.exp(min(max(x, xa + 0.1 * (xb - xa)), xb - 0.1 * (xb - xa))), slope
    near = sorted(finite, key=lambda t: abs(t[1] - aim))[:2] or [start]
    if len(near) == 2 and near[0][0] != near[1][0]:
        slope = (near[1][1] - near[0][1]) / (near[1][0] - near[0][0])
        slope = min(max(slope, 2.0 * BOUND_SLOPE), 0.5 * BOUND_SLOPE)
    return math.exp(near[0][0] + (aim - near[0][1]) / slope), slope


def run(comp: ClipCompressor, job: Job) -> CompressResult:
    tau = start_tau(comp, job)
    max_error_cm = job.max_error_cm
    size = None if max_error_cm is not None else (job.target if job.target is not None
                                                  else comp.size(tau))
    balance = job.leverage == "real" and not job.groups
    try:
        if max_error_cm is not None and balance:
            curves = rd_for_bound(comp, tau, max_error_cm, progress=job.stage("allocate"))
        else:
            curves = rd_balanced(comp, tau, size, max_error_cm, balance=balance,
                                 progress=job.stage("allocate"))
        if curves is not None and size is not None and len(comp.encode(curves)) > size:
            # the size estimate erred beyond SIZE_ESTIMATE_ERROR: again, coding every
            # choice near the target
            comp.size_error = math.inf
            curves = rd_balanced(comp, tau, size, max_error_cm, balance=balance,
                                 progress=job.stage("allocate"))
    except CompressionError:
        curves = None  # a clip too short for any choice to fit: the fixed curves do
    return finish(comp, job, tau, np.zeros(comp.num_coded), curves)
