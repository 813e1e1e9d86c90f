"""How much precision each channel gets: positional leverage and the thesis's allocation
heuristic (Fig. 3.3).

A rotation near the root moves every joint below it, so one degree of error there costs far more
joint-position error than one degree at a wrist.  :func:`channel_leverage` measures, frame by
frame, how far the joints move per unit of each channel (the analytic Jacobian of forward
kinematics, averaged over joints); the compressor weights each channel's spline fit and
quantisation step by it.  :func:`optimise_allocation` then runs the thesis's heuristic: move
smoothing from the channel that costs least when smoothed more to the one that gains most when
smoothed less, at constant file size.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from gateway.skeleton.kinematics import euler_matrices, global_transforms
from gateway.skeleton.model import POSITION_CHANNELS, ROTATION_CHANNELS, Skeleton

_AXES = {"X": np.array([1.0, 0.0, 0.0]), "Y": np.array([0.0, 1.0, 0.0]),
         "Z": np.array([0.0, 0.0, 1.0])}


def descendants(skeleton: Skeleton) -> list[set[int]]:
    """For each joint, the set of joints strictly below it."""
    below: list[set[int]] = [set() for _ in skeleton.joints]
    for j in range(len(skeleton.joints) - 1, 0, -1):
        parent = int(skeleton.parents[j])
        below[parent] |= below[j] | {j}
    return below


def channel_motions(skeleton: Skeleton, channels: np.ndarray, joints, fast: bool = False
                    ) -> Iterator[tuple[int, int, str, np.ndarray, list[int], np.ndarray]]:
    """Down the hierarchy, per channel: ``(column, joint j, channel name, world axis
    (frames, 3), listed joints strictly below j, their positions relative to j
    (frames, moved, 3))``.  The axis is the channel's world rotation axis ``ω`` (the parent's
    world axis for a position channel); a joint at ``p_d`` moves ``ω × (p_d − p_j)`` per
    radian of a rotation channel and ``ω`` per unit of a position channel.  ``fast``: numpy
    Euler products (``kinematics.local_rotations``; not bit for bit scipy's)."""
    channels = np.asarray(channels, dtype=np.float64)
    chosen = np.zeros(len(skeleton), dtype=bool)
    chosen[list(joints)] = True
    world_r, world_p = _transforms(skeleton, channels, fast)
    frames = channels.shape[0]
    below = descendants(skeleton)
    for j, joint in enumerate(skeleton.joints):
        if not joint.channels:
            continue
        moved = sorted(d for d in below[j] if chosen[d])
        start = int(skeleton.channel_starts[j])
        parent = int(skeleton.parents[j])
        frame = (world_r[:, parent] if parent >= 0
                 else np.broadcast_to(np.eye(3), (frames, 3, 3))).copy()
        if joint.axis is not None:
            frame = frame @ np.asarray(joint.axis, dtype=np.float64)
        rel = world_p[:, moved] - world_p[:, j][:, None, :]
        for k, name in enumerate(joint.channels):
            yield start + k, j, name, frame @ _AXES[name[0]], moved, rel
            if name not in POSITION_CHANNELS:
                angle = channels[:, start + k]
                frame = frame @ (euler_matrices(name[0], angle[:, None]) if fast else
                                 Rotation.from_euler(name[0], angle[:, None],
                                                     degrees=True).as_matrix())


_last_transforms: list = []  # [(skeleton, key, fast, world_r, world_p)]: the last motion's


def content_key(values: np.ndarray) -> bytes:
    """A digest of an array's shape and contents: the key of caches that hold results for a
    motion or for decoded values, without holding (or comparing) the array itself."""
    values = np.ascontiguousarray(values)
    return hashlib.blake2b(values.tobytes(), digest_size=16,
                           person=str(values.shape).encode()[:16]).digest()


def _transforms(skeleton: Skeleton, channels: np.ndarray, fast: bool
                ) -> tuple[np.ndarray, np.ndarray]:
    """``kinematics.global_transforms``, kept for the last motion: a compressor asks for the
    same motion's channel motions twice (its leverage, then ``rd``'s position Jacobian)."""
    values = np.ascontiguousarray(channels)
    key = content_key(values)
    for held, k, f, world_r, world_p in _last_transforms:
        if held is skeleton and k == key and f == fast:
            return world_r, world_p
    world_r, world_p = global_transforms(skeleton, values, fast=fast)
    # read-only: the callers share them; a long motion's are not held after its compression
    world_r.flags.writeable = False
    world_p.flags.writeable = False
    small = world_r.nbytes + world_p.nbytes <= _KEEP_TRANSFORM_BYTES
    _last_transforms[:] = [(skeleton, key, fast, world_r, world_p)] if small else []
    return world_r, world_p


#: Largest transforms kept (a minute at 30 fps of a 31-joint skeleton takes 5 MB).
_KEEP_TRANSFORM_BYTES = 32 << 20


def channel_leverage(skeleton: Skeleton, channels: np.ndarray, joints=None,
                     fast: bool = False) -> np.ndarray:
    """``(frames, channels)``: mean displacement of ``joints`` (default: real joints) per unit
    change of each channel (file length unit per degree for rotations, per unit for positions).

    It is ``(1/|joints|) Σ_d |ω × (p_d − p_j)|`` for a rotation channel of joint ``j`` about the
    world axis ``ω``, and the fraction of joints moved for a position channel.  ``fast``: see
    :func:`channel_motions`.
    """
    joints = skeleton.real_joints if joints is None else list(joints)
    out = np.zeros((np.shape(channels)[0], skeleton.num_channels))
    scale = 1.0 / max(len(joints), 1)
    listed = set(joints)
    for column, j, name, axis, moved, rel in channel_motions(skeleton, channels, joints, fast):
        if name in POSITION_CHANNELS:
            out[:, column] = (len(moved) + int(j in listed)) * scale
        elif moved:
            arm = np.linalg.norm(np.cross(axis[:, None, :], rel), axis=-1)
            out[:, column] = arm.sum(axis=1) * scale * (np.pi / 180.0)
    return out


def fit_weights(leverage: np.ndarray, floor: float = 0.1) -> np.ndarray:
    """Per-frame weights for the spline fits: the leverage, held above ``floor`` × its mean so
    frames where a channel happens to move nothing still constrain the curve a little."""
    mean = leverage.mean(axis=0)
    global_floor = 1e-6 * max(float(mean.max(initial=0.0)), 1e-12)
    low = np.maximum(floor * mean, global_floor)
    return np.maximum(leverage, low[None, :])


@dataclass
class AllocationResult:
    """The heuristic's outcome: per-channel log-smoothing offsets and its trace."""

    offsets: np.ndarray
    cost: float
    iterations: int
    history: list[float] = field(default_factory=list)
    sizes: list[int] = field(default_factory=list)
    evaluations: int = 0


def optimise_allocation(
    offsets: np.ndarray,
    cost: Callable[[np.ndarray], float],
    size: Callable[[np.ndarray], int],
    target_size: int,
    alpha: float = 0.5,
    max_iter: int = 20,
    max_count: int = 3,
    epsilon: float = 1e-4,
    progress: Callable[[int, int, float], None] | None = None,
    cost_delta: Callable[[np.ndarray, int, float], float] | None = None,
    moves_per_iteration: int = 1,
    candidates: int = 3,
    min_alpha: float | None = None,
    rate_delta: Callable[[np.ndarray, int, float], float] | None = None,
    prefetch: Callable[[np.ndarray, tuple[float, ...]], None] | None = None,
    cost_deltas: Callable[[np.ndarray, float], np.ndarray] | None = None,
) -> AllocationResult:
    """The thesis's heuristic (Fig. 3.3) over per-channel smoothing settings.

    ``offsets[i]`` is channel ``i``'s smoothing in log units (its tolerance is scaled by
    ``exp(offsets[i])``; ``S_0`` is the caller's start, e.g. all zeros = one ``smo`` for every
    channel).  Each iteration evaluates ``ΔCost+[i]`` (channel ``i`` smoothed more by ``α``) and
    ``ΔCost−[i]`` (smoothed less), takes ``i+`` = the channel that costs least when smoothed more
    and ``i−`` = the one that gains most when smoothed less, and lets a local search pick
    ``α+, α− ≤ α`` so that ``size`` stays within ``target_size``.  A move is kept when the cost
    falls by more than ``epsilon`` (relative); the search stops after ``max_iter`` iterations or
    ``max_count`` iterations in a row without such a gain.  ``cost_delta(offsets, i, step)``
    may supply the cost of a one-channel change faster than ``cost`` can.

    Extensions (defaults = the thesis's method): ``moves_per_iteration`` pairs of distinct
    channels may move in one iteration; ``candidates`` best ``i+`` and ``i−`` are tried;
    ``min_alpha`` < ``α`` halves ``α`` after an iteration without a move, down to ``min_alpha``;
    ``rate_delta(offsets, i, step)`` (the bits a one-channel change adds) ranks ``i+`` and
    ``i−`` by cost per bit instead of by cost alone.  ``prefetch(offsets, steps)`` is told
    before every channel is priced at each of ``steps``, so the caller can fit them together;
    ``cost_deltas(offsets, step)`` may price every channel's one-channel change at once.
    """
    min_alpha = alpha if min_alpha is None else min(float(min_alpha), alpha)
    s = np.asarray(offsets, dtype=np.float64).copy()
    n = len(s)
    current = cost(s)
    history, sizes = [current], [size(s)]
    evaluations = 1
    stale = 0
    iterations = 0
    tabu: set[tuple[int, int]] = set()

    def one_channel(i: int, step: float) -> float:
        if cost_delta is not None:
            return cost_delta(s, i, step)
        trial = s.copy()
        trial[i] += step
        return cost(trial)

    for iteration in range(max_iter):
        iterations = iteration + 1
        if prefetch is not None:
            prefetch(s, (alpha, -alpha))
        if cost_deltas is not None:
            plus = cost_deltas(s, alpha) - current
            minus = current - cost_deltas(s, -alpha)
        else:
            plus = np.array([one_channel(i, alpha) - current for i in range(n)])
            minus = np.array([current - one_channel(i, -alpha) for i in range(n)])
        evaluations += 2 * n
        # differences within rounding noise of the cost are ties (broken by channel order), so
        # the ranking does not hang on how the sums happened to be rounded
        noise = 1e-12 * abs(current)
        plus = np.round(plus / noise) * noise if noise > 0 else plus
        minus = np.round(minus / noise) * noise if noise > 0 else minus
        if rate_delta is not None:
            # rank by cost per bit: the distortion a saved bit costs, the gain a spent bit buys
            saved = np.array([-rate_delta(s, i, alpha) for i in range(n)])
            spent = np.array([rate_delta(s, i, -alpha) for i in range(n)])
            plus = np.where(saved > 0, plus / np.maximum(saved, 1e-9), np.inf)
            minus = np.where(spent > 0, minus / np.maximum(spent, 1e-9), -np.inf)
        moved = 0
        used: set[int] = set()
        # Try pairs best-first; a pair that failed before is not tried again at this state.
        # After a move, further pairs of untouched channels may move in the same iteration
        # (their ΔCost estimates are still those of independent channels).
        for i_plus in np.argsort(plus, kind="stable")[:candidates]:
            if moved >= moves_per_iteration:
                break
            for i_minus in np.argsort(-minus, kind="stable")[:candidates]:
                pair = (int(i_plus), int(i_minus))
                if i_plus == i_minus or pair in tabu or used & set(pair):
                    continue
                trial = _local_optimisation(s, pair[0], pair[1], alpha, size, target_size)
                evaluations += 8
                if trial is None:
                    tabu.add(pair)
                    continue
                value = cost(trial)
                evaluations += 1
                if value < current * (1.0 - epsilon):
                    s, current = trial, value
                    moved += 1
                    used |= set(pair)
                    tabu.clear()
                    break
                tabu.add(pair)
        history.append(current)
        sizes.append(size(s))
        if progress is not None:
            progress(iterations, max_iter, current)
        stale = 0 if moved else stale + 1
        if not moved and alpha > min_alpha * (1 + 1e-9):
            # no pair gains at this step size: refine it (the α schedule) before giving up
            alpha = max(alpha * 0.5, min_alpha)
            tabu.clear()
        if stale >= max_count:
            break
    return AllocationResult(s, current, iterations, history, sizes, evaluations)


def _local_optimisation(s: np.ndarray, i_plus: int, i_minus: int, alpha: float,
                        size: Callable[[np.ndarray], int], target_size: int,
                        steps: int = 6) -> np.ndarray | None:
    """Smooth ``i_plus`` more by ``α`` and ``i_minus`` less by the largest ``α− ≤ α`` (bisection)
    that keeps the file within ``target_size``; None when no ``α− > 0`` fits.  (Three steps
    instead of six cost 2 % of RMSE on 17_10 and 85_12.)"""
    base = s.copy()
    base[i_plus] += alpha
    trial = base.copy()
    trial[i_minus] -= alpha
    if size(trial) <= target_size:
        return trial
    lo, hi, best = 0.0, alpha, None
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        trial = base.copy()
        trial[i_minus] -= mid
        if size(trial) <= target_size:
            best, lo = trial, mid
        else:
            hi = mid
    return best


class SampledDistortion:
    """Mean distance of some joints from their reference positions on a few frames, where the
    cost of changing ONE channel is computed by turning (or shifting) just the subtree that
    channel moves — the same number forward kinematics of the whole skeleton gives, at a
    fraction of the cost (the heuristic asks for it twice per channel per iteration)."""

    def __init__(self, skeleton: Skeleton, reference: np.ndarray, joints) -> None:
        self.skeleton = skeleton
        self.reference = np.asarray(reference, dtype=np.float64)  # (S, J, 3)
        self.joints = np.asarray(list(joints), dtype=np.int64)
        below = descendants(skeleton)
        position = {j: k for k, j in enumerate(self.joints.tolist())}
        # per joint: indices (into self.joints) of the cost joints it moves, itself included
        self.moved = [np.array(sorted(position[d] for d in below[j] | {j} if d in position),
                               dtype=np.int64) for j in range(len(skeleton))]
        self.owner = np.empty(skeleton.num_channels, dtype=np.int64)
        for j in range(len(skeleton)):
            start = int(skeleton.channel_starts[j])
            self.owner[start : start + len(skeleton.joints[j].channels)] = j
        self.rotation_columns = [
            [int(skeleton.channel_starts[j]) + k for k, c in enumerate(joint.channels)
             if c in ROTATION_CHANNELS] for j, joint in enumerate(skeleton.joints)]
        # per channel, how costs_with prices changing it: (kind, detail) with kind "still"
        # (moves no cost joint), "full" (an ASF axis: whole-skeleton kinematics), "shift"
        # (detail: the axis) or "turn" (detail: the joint's rotation order)
        self.change_kind: list[tuple[str, object]] = []
        for c in range(skeleton.num_channels):
            j = int(self.owner[c])
            joint = skeleton.joints[j]
            name = joint.channels[c - int(skeleton.channel_starts[j])]
            if not len(self.moved[j]):
                self.change_kind.append(("still", None))
            elif joint.axis is not None:
                self.change_kind.append(("full", None))
            elif name in POSITION_CHANNELS:
                self.change_kind.append(("shift", POSITION_CHANNELS.index(name)))
            else:
                self.change_kind.append(("turn", joint.rotation_order))
        self.channels = None

    def set_state(self, channels: np.ndarray) -> float:
        """Take ``channels`` ``(S, C)`` (decoded, on the sampled frames) as the current state;
        returns its cost."""
        self.channels = np.array(channels, dtype=np.float64)
        self.world_r, self.world_p = global_transforms(self.skeleton, self.channels, fast=True)
        self.dist = np.linalg.norm(self.world_p[:, self.joints] - self.reference[:, self.joints],
                                   axis=-1)  # (S, K)
        self.total = float(self.dist.sum())
        self.moved_total = [float(self.dist[:, m].sum()) for m in self.moved]
        self._local = None  # costs_with's frames, made when first asked for
        return self.cost()

    def _local_frames(self) -> tuple[list, list, np.ndarray, np.ndarray]:
        """Per joint ``j``, in its parent's world frame about ``j``: the moved cost joints
        ``R_pᵀ(p − p_j)`` and their references ``R_pᵀ(ref − p_j)`` ``(S, k, 3)``; and every
        joint's parent rotation ``R_p`` and local rotation transposed ``L_jᵀ = R_jᵀ R_p``
        ``(S, J, 3, 3)``.  A one-channel change turns ``L_j`` into ``L_j'`` (or shifts ``j``):
        distances are the same in this frame, where the change is ``L_j' L_jᵀ`` alone."""
        if self._local is None:
            frames = self.channels.shape[0]
            parent_r = np.concatenate(
                [self.world_r, np.broadcast_to(np.eye(3), (frames, 1, 3, 3))],
                axis=1)[:, self.skeleton.parents]
            local_t = np.swapaxes(self.world_r, 2, 3) @ parent_r
            points, refs = [], []
            for j, moved in enumerate(self.moved):
                cols = self.joints[moved]
                pivot = self.world_p[:, j][:, None, :]
                back = parent_r[:, j]  # R_p; rows of R_pᵀ·x are x·R_p
                points.append(np.einsum("skb,sba->ska", self.world_p[:, cols] - pivot, back))
                refs.append(np.einsum("skb,sba->ska", self.reference[:, cols] - pivot, back))
            self._local = (points, refs, parent_r, local_t)
        return self._local

    def cost(self) -> float:
        return self.total / max(self.dist.size, 1)

    def cost_with(self, channel: int, values: np.ndarray) -> float:
        """The cost with skeleton channel ``channel`` replaced by ``values`` ``(S,)``."""
        j = int(self.owner[channel])
        moved = self.moved[j]
        if not len(moved):
            return self.cost()
        joint = self.skeleton.joints[j]
        parent = int(self.skeleton.parents[j])
        frames = self.channels.shape[0]
        parent_r = (self.world_r[:, parent] if parent >= 0
                    else np.broadcast_to(np.eye(3), (frames, 3, 3)))
        name = joint.channels[channel - int(self.skeleton.channel_starts[j])]
        points = self.world_p[:, self.joints[moved]]  # (S, k, 3)
        if name in POSITION_CHANNELS:
            axis = np.zeros(3)
            axis[POSITION_CHANNELS.index(name)] = 1.0
            if joint.axis is not None:
                return self._full_cost(channel, values)
            shift = (values - self.channels[:, channel])[:, None] * (parent_r @ axis)
            new = points + shift[:, None, :]
        else:
            if joint.axis is not None:
                return self._full_cost(channel, values)
            start = int(self.skeleton.channel_starts[j])
            cols = [start + k for k, c in enumerate(joint.channels) if c in ROTATION_CHANNELS]
            angles = self.channels[:, cols].copy()
            angles[:, cols.index(channel)] = values
            local = euler_matrices(joint.rotation_order, angles)
            turn = parent_r @ local @ np.swapaxes(self.world_r[:, j], 1, 2)  # new R_j · old R_jᵀ
            pivot = self.world_p[:, j][:, None, :]
            new = pivot + np.einsum("sab,skb->ska", turn, points - pivot)
        dist = np.linalg.norm(new - self.reference[:, self.joints[moved]], axis=-1)
        return (self.total - float(self.dist[:, moved].sum()) + float(dist.sum())) \
            / max(self.dist.size, 1)

    def costs_with(self, channels, values: np.ndarray) -> np.ndarray:
        """:meth:`cost_with` for many one-channel changes at once: ``channels[v]`` replaced by
        ``values[v]`` ``(S,)``, each change on its own.  Every change is a rigid motion of its
        joint's subtree (a turn about the joint, or a shift); distances are measured in the
        joint's parent frame (:meth:`_local_frames`), where a turn is ``L' Lᵀ`` and a shift
        is along the channel's own axis, all changes' moved points in one pass."""
        channels = np.asarray(channels, dtype=np.int64)
        values = np.asarray(values, dtype=np.float64)
        count = len(channels)
        out = np.full(count, self.cost())
        frames = self.channels.shape[0]
        owner = self.owner[channels]
        points, refs, _, local_t = self._local_frames()
        turn = np.broadcast_to(np.eye(3), (count, frames, 3, 3)).copy()
        shift = np.zeros((count, frames, 3))
        done = np.zeros(count, dtype=bool)
        by_order: dict[str, list[int]] = {}
        for v, c in enumerate(channels.tolist()):
            kind, detail = self.change_kind[c]
            if kind == "turn":
                by_order.setdefault(detail, []).append(v)
            elif kind == "shift":
                shift[v, :, detail] = values[v] - self.channels[:, c]
            else:
                if kind == "full":
                    out[v] = self._full_cost(c, values[v])
                done[v] = True
        for order, group in by_order.items():
            cols = np.array([self.rotation_columns[j] for j in owner[group].tolist()])
            angles = np.swapaxes(self.channels[:, cols], 0, 1)  # (G, S, rotations), a copy
            changed = np.argmax(cols == channels[group][:, None], axis=1)
            angles[np.arange(len(group)), :, changed] = values[group]
            local = euler_matrices(order, angles.reshape(-1, len(order))).reshape(
                len(group), frames, 3, 3)
            turn[group] = local @ np.swapaxes(local_t[:, owner[group]], 0, 1)  # L' Lᵀ
        live = np.flatnonzero(~done)
        if not len(live):
            return out
        joints_live = owner[live].tolist()
        sizes = np.array([len(self.moved[j]) for j in joints_live])
        variant = np.repeat(live, sizes)  # one row per (change, moved point)
        moved = np.concatenate([points[j] for j in joints_live], axis=1)  # (S, P, 3)
        reference = np.concatenate([refs[j] for j in joints_live], axis=1)
        gap = np.einsum("psab,spb->spa", turn[variant], moved) \
            + np.swapaxes(shift[variant], 0, 1) - reference
        dist = np.sqrt(np.einsum("spa,spa->sp", gap, gap)).sum(axis=0)
        new_sum = np.bincount(variant, weights=dist, minlength=count)[live]
        old_sum = np.array([self.moved_total[j] for j in joints_live])
        out[live] = (self.total - old_sum + new_sum) / max(self.dist.size, 1)
        return out

    def _full_cost(self, channel: int, values: np.ndarray) -> float:
        channels = self.channels.copy()
        channels[:, channel] = values
        _, world_p = global_transforms(self.skeleton, channels, fast=True)
        return float(np.mean(np.linalg.norm(world_p[:, self.joints]
                                            - self.reference[:, self.joints], axis=-1)))


def lagrangian_allocation(distortion: np.ndarray, rate: np.ndarray, budget: float,
                          iterations: int = 50) -> np.ndarray:
    """Equal-slope choice among per-channel options: ``distortion[c, k]`` and ``rate[c, k]``
    (any units) of option ``k`` for channel ``c``; returns the option index per channel that
    minimises ``Σ D + λ Σ R`` for the smallest ``λ`` whose total rate fits ``budget``."""
    return EqualSlope(distortion, rate).allocate(budget, iterations)


#: An option more than this fraction of its channel's largest distortion above the channel's
#: lower convex hull is never the choice at any slope (its ``D + λ·R`` exceeds the hull's by
#: that much at every ``λ``, far beyond rounding): :class:`EqualSlope` drops it.
HULL_TOLERANCE = 1e-6


class EqualSlope:
    """:func:`lagrangian_allocation` and :func:`choose_at_slope` for one table, many times:
    each channel keeps only its options on (or within rounding of) the lower convex hull of
    its ``(rate, distortion)`` points, the only ones ``D + λ·R`` can pick for ``λ > 0``, so
    each choice weighs ~20 options instead of the table's ~200 (same answers: the kept
    options stay in index order, so ties still go to the lowest index as ``np.argmin``
    breaks them)."""

    def __init__(self, distortion: np.ndarray, rate: np.ndarray) -> None:
        self.distortion = np.asarray(distortion, dtype=np.float64)
        self.rate = np.asarray(rate, dtype=np.float64)
        kept = hull_options(self.distortion, self.rate)
        width = max((len(k) for k in kept), default=0) or 1
        # per channel its kept options, padded with infinite costs; a channel without a
        # finite option keeps option 0 as it is (np.argmin over all-infinite costs takes it)
        self.options = np.zeros((len(kept), width), dtype=np.int64)
        self.d = np.full((len(kept), width), np.inf)
        self.r = np.full((len(kept), width), np.inf)
        for c, k in enumerate(kept):
            if not len(k) and self.distortion.shape[1]:
                k = np.zeros(1, dtype=np.int64)
            self.options[c, : len(k)] = k
            self.d[c, : len(k)] = self.distortion[c, k]
            self.r[c, : len(k)] = self.rate[c, k]
        self.rows = np.arange(len(kept))

    def choose(self, lam: float) -> np.ndarray:
        """:func:`choose_at_slope` of the whole table (``λ > 0``)."""
        return self.options[self.rows, self._pick(lam)]

    def _pick(self, lam: float) -> np.ndarray:
        with np.errstate(invalid="ignore"):
            total = self.d + lam * self.r
        return np.argmin(np.where(np.isnan(total), np.inf, total), axis=1)

    def _total(self, lam: float) -> float:
        return float(self.r[self.rows, self._pick(lam)].sum())

    def allocate(self, budget: float, iterations: int = 50) -> np.ndarray:
        """:func:`lagrangian_allocation`'s choice (the same bisection on ``λ``)."""
        lo, hi = 0.0, 1.0
        while self._total(hi) > budget and hi < 1e30:
            hi *= 4.0
        if self._total(hi) > budget:
            return np.argmin(self.rate, axis=1)  # the budget is below every choice: the cheapest
        for _ in range(iterations):
            mid = 0.5 * (lo + hi)
            if self._total(mid) > budget:
                lo = mid
            else:
                hi = mid
        return self.choose(hi)


def hull_options(distortion: np.ndarray, rate: np.ndarray) -> list[np.ndarray]:
    """Per channel (row), the indices (ascending) of the options a positive slope can choose:
    those within ``HULL_TOLERANCE`` of the lower convex hull of the row's finite ``(rate,
    distortion)`` points, between the cheapest and the most accurate, but for exact repeats
    of an earlier option; and every option with a kept option's rate and a lower index (at a
    slope so steep that ``λ·R`` swamps the distortion in floating point the two tie, and
    ``np.argmin`` takes the lower index)."""
    finite = np.isfinite(distortion) & np.isfinite(rate)
    d = np.where(finite, distortion, np.inf)
    r = np.where(finite, rate, np.inf)
    order = np.lexsort((d, r), axis=1)  # per row: rate, then distortion, then index
    rows = np.arange(len(d))[:, None]
    ds, rs, live = d[rows, order], r[rows, order], finite[rows, order]
    previous = np.concatenate([np.full((len(d), 1), np.inf), ds[:, :-1]], axis=1)
    pareto = (ds < np.minimum.accumulate(previous, axis=1)) & live  # below every cheaper one
    same_rate = np.zeros_like(live)
    same_rate[:, 1:] = rs[:, 1:] == rs[:, :-1]
    repeat = same_rate & (ds == previous)
    scale = np.max(np.where(finite, np.abs(distortion), 0.0), axis=1, initial=0.0)
    near = np.zeros_like(live)
    for c in range(len(d)):
        front = np.flatnonzero(pareto[c])
        if not len(front):
            continue
        x, y = rs[c, front].tolist(), ds[c, front].tolist()
        hull: list[int] = []
        for k in range(len(x)):
            while len(hull) >= 2:
                a, b = hull[-2], hull[-1]
                # b on or above the chord a–k: not a vertex
                if (x[b] - x[a]) * (y[k] - y[a]) - (y[b] - y[a]) * (x[k] - x[a]) <= 0.0:
                    hull.pop()
                else:
                    break
            hull.append(k)
        hx, hy = rs[c, front[hull]], ds[c, front[hull]]
        with np.errstate(invalid="ignore"):
            near[c] = live[c] & (rs[c] <= hx[-1]) & (
                ds[c] - np.interp(rs[c], hx, hy) <= HULL_TOLERANCE * scale[c])
    keep = near & ~repeat
    # equal rates sit together in each row's order: one group each
    group = (np.cumsum(~same_rate, axis=1) + rows * d.shape[1]).ravel()
    last = np.full(d.size + len(d), -1)
    np.maximum.at(last, group[keep.ravel()], order.ravel()[keep.ravel()])
    keep |= live & (order < last[group].reshape(order.shape))
    chosen = np.zeros_like(keep)
    chosen[rows, order] = keep
    return [np.flatnonzero(row) for row in chosen]


def choose_at_slope(distortion: np.ndarray, rate: np.ndarray, lam: float) -> np.ndarray:
    """Per channel, the option minimising ``D + λ·R`` (options with infinite cost never win)."""
    with np.errstate(invalid="ignore"):
        total = np.asarray(distortion) + lam * np.asarray(rate)
    return np.argmin(np.where(np.isnan(total), np.inf, total), axis=1)
