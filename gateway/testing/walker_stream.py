"""Continuous test streams of several performers in turn, for the live gait watcher.

Recorded clips of one skeleton (walks of different subjects, or non-walking motion) are joined
into one stream with a standing pause (the last pose held, with a small sway) and a turn on
the spot (the root's heading ramped about the vertical while the pose blends into the next
clip's first frame) between them.  Each clip is turned about the vertical and shifted so that
it starts where and facing how the turn ended: the root never jumps.  The parts are labelled
with their kind, times and performer, so a benchmark can say which flag fell where.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from gateway.errors import SkeletonError
from gateway.skeleton.kinematics import euler_near, local_rotations
from gateway.skeleton.model import POSITION_CHANNELS, Motion, Skeleton, guess_unit_cm
from gateway.skeleton.resample import resample

#: Stream frame rate (the camera's and most AMASS walks').
STREAM_FPS = 30.0


@dataclass(frozen=True)
class StreamPart:
    """One stretch of the stream: ``kind`` is ``walk``, ``clip`` (non-walking motion),
    ``stand`` or ``turn``; times in seconds from the stream's first frame, ``end`` exclusive."""

    kind: str
    start: float
    end: float
    subject: str = ""
    trial: str = ""


@dataclass
class PerformerStream:
    """The joined stream (``motion``, at :data:`STREAM_FPS`) and its labelled parts."""

    motion: Motion
    parts: list[StreamPart]

    def performers(self) -> list[StreamPart]:
        return [p for p in self.parts if p.kind in ("walk", "clip")]


def _root_columns(skeleton: Skeleton) -> tuple[int, list[int], list[int]]:
    """The root joint and its position and rotation channel columns (all three of each)."""
    root = int(np.flatnonzero(skeleton.parents < 0)[0])
    joint = skeleton.joints[root]
    start = int(skeleton.channel_starts[root])
    pos = [start + k for k, c in enumerate(joint.channels) if c in POSITION_CHANNELS]
    rot = [start + k for k, c in enumerate(joint.channels) if c not in POSITION_CHANNELS]
    if len(pos) != 3 or len(rot) != 3:
        raise SkeletonError(f"the root {joint.name} needs three position and three rotation "
                            f"channels to be moved, it has {joint.channels}")
    # channels are named Xposition..: reorder so that pos[0] is x, pos[1] y, pos[2] z
    pos.sort(key=lambda c: "XYZ".index(skeleton.channel_labels[c].split(".")[-1][0].upper()))
    return root, pos, rot


def _rotating_joints(skeleton: Skeleton) -> list[tuple[int, str, list[int]]]:
    """``(joint, order, columns)`` of every joint with rotation channels (three each)."""
    out = []
    for j, joint in enumerate(skeleton.joints):
        order = joint.rotation_order
        if not order:
            continue
        if len(order) != 3:
            raise SkeletonError(f"joint {joint.name} has {len(order)} rotation channels; the "
                                "stream builder blends three-channel joints only")
        start = int(skeleton.channel_starts[j])
        cols = [start + k for k, c in enumerate(joint.channels) if c not in POSITION_CHANNELS]
        out.append((j, order, cols))
    return out


class _Frame:
    """Heading arithmetic about a fixed world vertical ``up``."""

    def __init__(self, up: np.ndarray, root_rotation: np.ndarray) -> None:
        self.up = up / np.linalg.norm(up)
        helper = np.eye(3)[int(np.argmin(np.abs(self.up)))]
        self.e1 = np.cross(helper, self.up)
        self.e1 /= np.linalg.norm(self.e1)
        self.e2 = np.cross(self.up, self.e1)
        # the root's local axis that points along e1 in the first clip's first frame: upright
        # bodies keep it near the horizontal, so its direction reads as the heading
        self.local = root_rotation.T @ self.e1

    def heading(self, rotations: np.ndarray) -> np.ndarray:
        """``(n,)`` heading angles (rad) of root rotations ``(n, 3, 3)``."""
        axis = rotations @ self.local
        return np.unwrap(np.arctan2(axis @ self.e2, axis @ self.e1))

    def yaw(self, angles: np.ndarray) -> np.ndarray:
        """``(n, 3, 3)`` rotations about ``up`` by ``angles`` (rad)."""
        return Rotation.from_rotvec(np.outer(np.atleast_1d(angles), self.up)).as_matrix()

    def horizontal(self, p: np.ndarray) -> np.ndarray:
        return p - np.outer(p @ self.up, self.up) if p.ndim == 2 else p - (p @ self.up) * self.up


def _to_channels(skeleton: Skeleton, rotations: np.ndarray, root_pos: np.ndarray,
                 reference: np.ndarray) -> np.ndarray:
    """Channels from local rotations ``(n, joints, 3, 3)`` and root positions ``(n, 3)``,
    the Euler triples nearest ``reference`` ``(n, channels)``."""
    out = reference.copy()
    _, pos, _ = _root_columns(skeleton)
    out[:, pos] = root_pos
    for j, order, cols in _rotating_joints(skeleton):
        out[:, cols] = euler_near(rotations[:, j], order, reference[:, cols])
    return out


def _smoothstep(n: int) -> np.ndarray:
    w = (np.arange(n) + 1) / (n + 1)
    return w * w * (3 - 2 * w)


def join_performers(clips: list[tuple[Motion, str, str, str]], up: np.ndarray,
                    rng: np.random.Generator, stand_s: tuple[float, float] = (1.5, 3.0),
                    turn_deg: tuple[float, float] = (90.0, 180.0),
                    turn_s: tuple[float, float] = (1.0, 2.0), sway_cm: float = 1.0,
                    lead_s: float = 1.0) -> PerformerStream:
    """Join ``(motion, kind, subject, trial)`` clips (one skeleton; ``kind`` ``walk`` or
    ``clip``) into one stream at :data:`STREAM_FPS`: ``lead_s`` of standing first, then each
    clip followed by a stand and a turn (durations and angle drawn from ``rng`` in the given
    ranges, the turn's direction at random).  ``up`` is the world vertical of the clips."""
    if not clips:
        raise SkeletonError("no clips to join")
    skeleton = clips[0][0].skeleton
    for m, *_ in clips:
        if m.skeleton.fingerprint() != skeleton.fingerprint():
            raise SkeletonError(f"{m.source or 'a clip'}: another skeleton than the first clip's")
    fps = STREAM_FPS
    clips = [(m if abs(m.fps - fps) < 0.01 else resample(m, fps), *rest) for m, *rest in clips]
    root, pos_cols, _ = _root_columns(skeleton)
    unit_cm = clips[0][0].unit_cm or guess_unit_cm(skeleton)[0]
    sway = sway_cm / unit_cm
    rot0 = local_rotations(skeleton, clips[0][0].channels[:1])[0, root]
    frame = _Frame(np.asarray(up, dtype=np.float64), rot0)

    pieces: list[np.ndarray] = []
    parts: list[StreamPart] = []
    count = 0

    def add(block: np.ndarray, kind: str, subject: str = "", trial: str = "") -> None:
        nonlocal count
        pieces.append(block)
        parts.append(StreamPart(kind, count / fps, (count + len(block)) / fps, subject, trial))
        count += len(block)

    def stand(last: np.ndarray, seconds: float) -> np.ndarray:
        n = max(1, int(round(seconds * fps)))
        block = np.repeat(last[None], n, axis=0)
        t = np.arange(n) / fps
        # body sway: a slow horizontal drift of the root and a fraction of a degree on every
        # rotation, both fading in from the held frame so the join stays continuous
        fade = np.minimum(t / 0.5, 1.0)
        phase = rng.uniform(0, 2 * np.pi, 2)
        drift = sway * (np.outer(np.sin(2 * np.pi * 0.25 * t + phase[0]), frame.e1) +
                        np.outer(np.sin(2 * np.pi * 0.17 * t + phase[1]), frame.e2))
        block[:, pos_cols] += fade[:, None] * drift
        rot_cols = skeleton.rotation_channel_columns()
        wobble = rng.normal(0, 0.3, (1, int(rot_cols.sum()))) * \
            np.sin(2 * np.pi * 0.3 * t)[:, None]
        block[:, rot_cols] += fade[:, None] * wobble
        return block

    def turn(last: np.ndarray, target: np.ndarray, seconds: float, angle: float) -> np.ndarray:
        """From pose ``last`` to ``target`` (already placed) while the heading ramps by
        ``angle`` (rad); the root stays on the spot."""
        n = max(2, int(round(seconds * fps)))
        w = _smoothstep(n)
        ends = np.stack([last, target])
        rots = local_rotations(skeleton, ends)
        heads = frame.heading(rots[:, root])
        out = np.empty((n, len(skeleton), 3, 3))
        for j in range(len(skeleton)):
            if j == root:
                # the root's tilt (its rotation less the heading) blends; the heading ramps
                tilt = frame.yaw(-heads) @ rots[:, root]
                tilts = Slerp([0.0, 1.0], Rotation.from_matrix(tilt))(w).as_matrix()
                out[:, j] = frame.yaw(heads[0] + angle * w) @ tilts
            else:
                out[:, j] = Slerp([0.0, 1.0], Rotation.from_matrix(rots[:, j]))(w).as_matrix()
        root_pos = (1 - w)[:, None] * last[pos_cols] + w[:, None] * target[pos_cols]
        reference = (1 - w)[:, None] * last + w[:, None] * target
        return _to_channels(skeleton, out, root_pos, reference)

    def place(channels: np.ndarray, heading: float, at: np.ndarray) -> np.ndarray:
        """The clip turned about the vertical so its first frame faces ``heading`` and moved so
        its first root position is ``at`` horizontally (heights kept)."""
        rots = local_rotations(skeleton, channels)
        psi = heading - frame.heading(rots[:1, root])[0]
        yaw = frame.yaw(psi)[0]
        rots[:, root] = yaw @ rots[:, root]
        p = channels[:, pos_cols]
        p0 = frame.horizontal(p[0])
        moved = (p - p0) @ yaw.T + frame.horizontal(at)
        return _to_channels(skeleton, rots, moved, channels)

    last = clips[0][0].channels[0].copy()
    if lead_s > 0:
        add(stand(last, lead_s), "stand")
        last = pieces[-1][-1]
    for k, (motion, kind, subject, trial) in enumerate(clips):
        if kind not in ("walk", "clip"):
            raise SkeletonError(f"clip kind must be walk or clip, not {kind!r}")
        heading = float(frame.heading(local_rotations(skeleton, last[None])[:, root])[0])
        if k == 0:
            placed = place(motion.channels, heading, last[pos_cols])
        else:
            angle = np.deg2rad(rng.uniform(*turn_deg)) * rng.choice([-1.0, 1.0])
            placed = place(motion.channels, heading + angle, last[pos_cols])
            # the turn's last frame comes just before the clip's first
            add(turn(last, placed[0], rng.uniform(*turn_s), angle), "turn")
        add(placed, kind, subject, trial)
        add(stand(placed[-1], rng.uniform(*stand_s)), "stand")
        last = pieces[-1][-1]
    channels = np.concatenate(pieces)
    motion = dataclasses.replace(clips[0][0], channels=channels, frame_time=1.0 / fps,
                                 source="joined stream", meta={})
    return PerformerStream(motion, parts)


def stretched(motion: Motion, rate: float) -> Motion:
    """``motion`` played ``rate`` times as fast (root speed included), at :data:`STREAM_FPS`:
    more non-walking material from the same recordings."""
    if not rate > 0:
        raise SkeletonError(f"playback rate must be positive, not {rate}")
    faster = motion.with_channels(motion.channels, frame_time=motion.frame_time / rate)
    return resample(faster, STREAM_FPS)


@dataclass
class PerformerFlags:
    """What the watcher flagged for one performer: the subjects flagged (in order) and, per
    flag, the stream time it went out (s)."""

    part: StreamPart
    subjects: list[str]
    emitted: list[float]
    first_cycle_end: float | None = None

    @property
    def flagged_once(self) -> bool:
        return len(self.subjects) == 1

    @property
    def right(self) -> bool:
        return self.flagged_once and self.subjects[0] == self.part.subject

    @property
    def delay_s(self) -> float | None:
        """From the walk's first frame to its first flag."""
        return self.emitted[0] - self.part.start if self.emitted else None

    @property
    def delay_after_cycle_s(self) -> float | None:
        """From the heel strike closing the walk's first full cycle to its first flag."""
        if not self.emitted or self.first_cycle_end is None:
            return None
        return self.emitted[0] - self.first_cycle_end


def attribute_flags(stream: PerformerStream, flags: list[tuple[float, str, float]]
                    ) -> tuple[list[PerformerFlags], list[tuple[float, str, str]]]:
    """``flags`` ``(emitted, subject, cycle_time)``: each flag goes to the part holding the heel
    strike its newest cycle closed on (``cycle_time``), so a flag sent just after a walk ended
    is still that walker's.  Returns the per-performer flags and the flags whose cycle lies in a
    stand or a turn ``(emitted, subject, part kind)``."""
    performers = [PerformerFlags(p, [], []) for p in stream.performers()]
    stray = []
    for emitted, subject, at in flags:
        part = next((p for p in stream.parts if p.start <= at < p.end), stream.parts[-1])
        owner = next((f for f in performers if f.part == part), None)
        if owner is None:
            stray.append((emitted, subject, part.kind))
        else:
            owner.subjects.append(subject)
            owner.emitted.append(emitted)
    return performers, stray


def first_cycle_ends(stream: PerformerStream) -> list[float | None]:
    """Per performer, the stream time of the first heel strike inside its part that closes a
    full gait cycle (either foot; the cycle may open on the turn's last step), found offline
    on the whole stream (:func:`kinematic_cycles`), or None: the reference a live flag's
    delay is measured from."""
    from gateway.gait.angles import motion_kinematics
    from gateway.gait.cycles import kinematic_cycles

    cycles = kinematic_cycles(motion_kinematics(stream.motion))
    out = []
    for part in stream.performers():
        inside = [c.end for c in cycles if part.start <= c.end <= part.end]
        out.append(min(inside) if inside else None)
    return out
