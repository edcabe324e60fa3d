"""A procedural humanoid, procedural motions and the bundled sample stages.

The generator works in its own canonical frame: meters, Y-up, the character
facing +Z (its left is +X), the ground at ``y = 0``. Motions are built from
smooth periodic curves; the legs (and the jabbing arm) are posed with analytic
two-bone IK so planted feet stay exactly where they were put. The results are
per-frame LOCAL joint transforms, ready for a ``SkelAnimation``.

:func:`write_stage` / :func:`write_clip_stage` convert to the stage's units and
up axis *in the joint data* (the root joint carries the unit/axis change; no
Xform is authored) and write ``UsdSkel`` prims plus optional ``UsdGeom.Sphere``
obstacles. :func:`write_sample` writes each bundled sample in ``samples/``.

Rotation conventions: quaternions are ``(w, x, y, z)``; 3x3 rotation matrices
here are column-vector matrices (``v' = R @ v``), which represent the same
rotation as USD's row-vector ``v' = v @ R.T``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Sequence

import numpy as np

__all__ = [
    "JOINTS", "PARENTS", "REST_OFFSETS", "CLIP_NAMES", "SAMPLE_NAMES",
    "Clip", "Sphere", "clip", "place", "rest_world_positions",
    "write_stage", "write_clip_stage", "write_sample", "sample_spheres",
    "PUNCH_TIMES", "ATTACKER_YAW", "ATTACKER_OFFSET",
]

# --------------------------------------------------------------------------
# Skeleton
# --------------------------------------------------------------------------

#: (name, parent name, rest offset from the parent in meters). Rest pose: an
#: upright 1.75 m adult, arms hanging straight down, every joint frame aligned
#: with the canonical axes (identity local rotations).
_SKELETON = (
    ("Hips", None, (0.0, 0.95, 0.0)),
    ("Spine", "Hips", (0.0, 0.10, 0.0)),
    ("Chest", "Spine", (0.0, 0.20, 0.0)),
    ("Neck", "Chest", (0.0, 0.22, 0.0)),
    ("Head", "Neck", (0.0, 0.13, 0.01)),
    ("Shoulder_L", "Chest", (0.035, 0.17, 0.0)),
    ("UpperArm_L", "Shoulder_L", (0.155, 0.0, -0.01)),
    ("LowerArm_L", "UpperArm_L", (0.0, -0.29, 0.0)),
    ("Hand_L", "LowerArm_L", (0.0, -0.25, 0.0)),
    ("Shoulder_R", "Chest", (-0.035, 0.17, 0.0)),
    ("UpperArm_R", "Shoulder_R", (-0.155, 0.0, -0.01)),
    ("LowerArm_R", "UpperArm_R", (0.0, -0.29, 0.0)),
    ("Hand_R", "LowerArm_R", (0.0, -0.25, 0.0)),
    ("UpperLeg_L", "Hips", (0.09, -0.06, 0.0)),
    ("LowerLeg_L", "UpperLeg_L", (0.0, -0.41, 0.0)),
    ("Foot_L", "LowerLeg_L", (0.0, -0.40, 0.0)),
    ("Toe_L", "Foot_L", (0.0, -0.06, 0.14)),
    ("UpperLeg_R", "Hips", (-0.09, -0.06, 0.0)),
    ("LowerLeg_R", "UpperLeg_R", (0.0, -0.41, 0.0)),
    ("Foot_R", "LowerLeg_R", (0.0, -0.40, 0.0)),
    ("Toe_R", "Foot_R", (0.0, -0.06, 0.14)),
)


def _build_tokens():
    names = [n for n, _, _ in _SKELETON]
    index = {n: i for i, n in enumerate(names)}
    tokens, parents = [], []
    for n, p, _ in _SKELETON:
        if p is None:
            tokens.append(n)
            parents.append(-1)
        else:
            tokens.append(tokens[index[p]] + "/" + n)
            parents.append(index[p])
    return names, index, tokens, np.array(parents, dtype=np.int64)


_NAMES, _IDX, _TOKENS, _PARENTS = _build_tokens()
#: Joint tokens (UsdSkel paths, e.g. ``"Hips/Spine"``), in Skeleton order.
JOINTS = tuple(_TOKENS)
#: Parent index per joint, ``(J,) int`` (-1 for the root).
PARENTS = _PARENTS.copy()
#: Rest offsets from the parent (root: world position), ``(J,3) float``, meters.
REST_OFFSETS = np.array([o for _, _, o in _SKELETON], dtype=np.float64)

_THIGH = 0.41
_SHIN = 0.40
_UPPER_ARM = 0.29
_FOREARM = 0.25
_ANKLE_HEIGHT = 0.08

#: Motion names accepted by :func:`clip`, with their durations in seconds.
_DURATIONS = {"walk": 3.0, "twist": 3.0, "punch": 2.5, "idle": 2.5}
CLIP_NAMES = tuple(_DURATIONS)


# --------------------------------------------------------------------------
# Small rotation helpers (vectorized over a leading frame axis)
# --------------------------------------------------------------------------

def _axis_rot(axis: int, angle) -> np.ndarray:
    """Rotation matrices about a canonical axis.

    Parameters
    ----------
    axis : int
        0, 1 or 2 for X, Y, Z.
    angle : (F,) float or float
        Angle in radians (right-handed).

    Returns
    -------
    R : (F,3,3) float
    """
    a = np.atleast_1d(np.asarray(angle, dtype=np.float64))
    c, s = np.cos(a), np.sin(a)
    R = np.zeros(a.shape + (3, 3))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R[..., axis, axis] = 1.0
    R[..., i, i] = c
    R[..., j, j] = c
    R[..., i, j] = -s
    R[..., j, i] = s
    return R


def _rx(a):
    return _axis_rot(0, a)


def _ry(a):
    return _axis_rot(1, a)


def _rz(a):
    return _axis_rot(2, a)


def _deg(x):
    return np.radians(x)


def _normalize(v: np.ndarray) -> np.ndarray:
    """Unit vectors along the last axis, ``(...,3) -> (...,3)``."""
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _mat_to_quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrices to unit quaternions.

    Parameters
    ----------
    R : (...,3,3) float
        Column-vector rotation matrices.

    Returns
    -------
    q : (...,4) float
        ``(w, x, y, z)`` with ``w >= 0``.
    """
    R = np.asarray(R, dtype=np.float64)
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    cand = np.stack([tr, m00, m11, m22], axis=-1)
    k = np.argmax(cand, axis=-1)
    q = np.zeros(R.shape[:-2] + (4,))
    # Case w largest.
    s = np.sqrt(np.maximum(1.0 + tr, 1e-300)) * 2.0
    qw = np.stack([0.25 * s, (R[..., 2, 1] - R[..., 1, 2]) / s,
                   (R[..., 0, 2] - R[..., 2, 0]) / s, (R[..., 1, 0] - R[..., 0, 1]) / s], -1)
    s = np.sqrt(np.maximum(1.0 + m00 - m11 - m22, 1e-300)) * 2.0
    qx = np.stack([(R[..., 2, 1] - R[..., 1, 2]) / s, 0.25 * s,
                   (R[..., 0, 1] + R[..., 1, 0]) / s, (R[..., 0, 2] + R[..., 2, 0]) / s], -1)
    s = np.sqrt(np.maximum(1.0 - m00 + m11 - m22, 1e-300)) * 2.0
    qy = np.stack([(R[..., 0, 2] - R[..., 2, 0]) / s, (R[..., 0, 1] + R[..., 1, 0]) / s,
                   0.25 * s, (R[..., 1, 2] + R[..., 2, 1]) / s], -1)
    s = np.sqrt(np.maximum(1.0 - m00 - m11 + m22, 1e-300)) * 2.0
    qz = np.stack([(R[..., 1, 0] - R[..., 0, 1]) / s, (R[..., 0, 2] + R[..., 2, 0]) / s,
                   (R[..., 1, 2] + R[..., 2, 1]) / s, 0.25 * s], -1)
    for case, val in enumerate((qw, qx, qy, qz)):
        sel = k == case
        q[sel] = val[sel]
    q = _normalize(q)
    return np.where(q[..., :1] < 0.0, -q, q)


def _quat_to_mat(q: np.ndarray) -> np.ndarray:
    """Quaternions ``(...,4)`` as ``(w, x, y, z)`` to rotation matrices ``(...,3,3)``."""
    from usdlattice.solve.pose import quat_to_matrix

    return quat_to_matrix(np.asarray(q, dtype=np.float64))


def _continuous(q: np.ndarray) -> np.ndarray:
    """Flip quaternion signs along frames so neighbours agree, ``(F,J,4) -> (F,J,4)``."""
    q = q.copy()
    for f in range(1, q.shape[0]):
        dot = np.sum(q[f] * q[f - 1], axis=-1)
        q[f, dot < 0] *= -1.0
    return q


def _min_jerk(u):
    """Minimum-jerk ease ``10u^3 - 15u^4 + 6u^5`` on [0, 1] (zero velocity and acceleration at ends)."""
    u = np.clip(u, 0.0, 1.0)
    return u * u * u * (10.0 + u * (-15.0 + 6.0 * u))


def _softmin(values: Sequence[np.ndarray], k: float) -> np.ndarray:
    """Smooth minimum (never above the true minimum), ``n x (F,) -> (F,)``."""
    v = np.stack(values)
    m = v.min(axis=0)
    return m - k * np.log(np.sum(np.exp(-(v - m) / k), axis=0))


# --------------------------------------------------------------------------
# Clip
# --------------------------------------------------------------------------

@dataclass
class Clip:
    """A baked skeletal motion as per-frame LOCAL joint transforms.

    Canonical frame: meters, Y-up, character facing +Z, ground at ``y = 0``
    (unless the clip was re-placed with :func:`place`).

    Attributes
    ----------
    name : str
        Motion name (``"walk"``, ``"twist"``, ``"punch"``, ``"idle"``).
    joints : list of str
        Joint tokens (UsdSkel paths) in Skeleton order, ``J`` of them.
    parents : (J,) int
        Parent index per joint, -1 for the root.
    rest_translations : (J,3) float
        Rest local translations, meters.
    rest_rotations : (J,4) float
        Rest local rotations, ``(w, x, y, z)``.
    rest_scales : (J,3) float
        Rest local scales.
    translations : (F,J,3) float
        Per-frame local translations, meters.
    rotations : (F,J,4) float
        Per-frame local rotations, unit quaternions ``(w, x, y, z)``.
    scales : (F,J,3) float
        Per-frame local scales (all ones).
    fps : float
        Frames per second of the samples (frame ``i`` is at ``i / fps`` s).
    contacts : dict of str to (F,) bool
        Plant flags per joint token, for the ``Foot_*`` (ankle: foot flat on
        the ground) and ``Toe_*`` joints (toe on the ground: flat foot or
        heel-off): True where that joint is planted, i.e. fixed in the world.
    """

    name: str
    joints: list
    parents: np.ndarray
    rest_translations: np.ndarray
    rest_rotations: np.ndarray
    rest_scales: np.ndarray
    translations: np.ndarray
    rotations: np.ndarray
    scales: np.ndarray
    fps: float = 30.0
    contacts: dict = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return int(self.translations.shape[0])

    @property
    def n_joints(self) -> int:
        return int(self.translations.shape[1])

    @property
    def times(self) -> np.ndarray:
        """Sample times in seconds, ``(F,) float``."""
        return np.arange(self.n_frames) / float(self.fps)

    def world_transforms(self) -> np.ndarray:
        """Forward kinematics in the clip's frame.

        Returns
        -------
        M : (F,J,4,4) float
            Joint world transforms, USD row-vector convention (rotation in
            ``M[:3,:3]`` as ``R.T``, translation in ``M[3,:3]``), meters.
        """
        return _fk_matrices(self.parents, self.translations, self.rotations, self.scales)

    def world_positions(self) -> np.ndarray:
        """Joint world positions, ``(F,J,3) float``, meters in the clip's frame."""
        return self.world_transforms()[:, :, 3, :3]

    def rest_world_transforms(self) -> np.ndarray:
        """Rest-pose joint world transforms, ``(J,4,4) float`` (row-vector convention)."""
        return _fk_matrices(self.parents, self.rest_translations[None],
                            self.rest_rotations[None], self.rest_scales[None])[0]


def _fk_matrices(parents, t, q, s) -> np.ndarray:
    """World matrices from local TRS, ``(F,J,3),(F,J,4),(F,J,3) -> (F,J,4,4)`` (row vectors)."""
    F, J = t.shape[:2]
    local = np.zeros((F, J, 4, 4))
    local[..., :3, :3] = np.swapaxes(_quat_to_mat(q), -1, -2) * s[..., :, None]
    local[..., 3, :3] = t
    local[..., 3, 3] = 1.0
    world = np.empty_like(local)
    for j in range(J):
        p = parents[j]
        world[:, j] = local[:, j] if p < 0 else local[:, j] @ world[:, p]
    return world


def rest_world_positions() -> np.ndarray:
    """Rest-pose joint positions of the procedural humanoid, ``(J,3) float``, meters."""
    P = np.zeros((len(JOINTS), 3))
    for j, p in enumerate(PARENTS):
        P[j] = REST_OFFSETS[j] if p < 0 else P[p] + REST_OFFSETS[j]
    return P


# --------------------------------------------------------------------------
# Pose construction
# --------------------------------------------------------------------------

class _Pose:
    """Per-frame local rotations plus a root trajectory; globals on demand."""

    def __init__(self, F: int):
        self.F = F
        J = len(JOINTS)
        self.L = np.tile(np.eye(3), (F, J, 1, 1))
        self.root = np.tile(REST_OFFSETS[0], (F, 1))
        self.contacts: dict = {}

    def set(self, name: str, R: np.ndarray) -> None:
        self.L[:, _IDX[name]] = np.broadcast_to(R, (self.F, 3, 3))

    def fk(self):
        """Globals ``(F,J,3,3)`` and positions ``(F,J,3)``."""
        F, J = self.F, len(JOINTS)
        G = np.empty((F, J, 3, 3))
        P = np.empty((F, J, 3))
        for j in range(J):
            p = PARENTS[j]
            if p < 0:
                G[:, j] = self.L[:, j]
                P[:, j] = self.root
            else:
                G[:, j] = G[:, p] @ self.L[:, j]
                P[:, j] = P[:, p] + np.einsum("fab,b->fa", G[:, p], REST_OFFSETS[j])
        return G, P

    def set_global(self, name: str, Gdesired: np.ndarray, G: np.ndarray) -> None:
        """Set a joint's local rotation so that its global becomes ``Gdesired`` ``(F,3,3)``."""
        j = _IDX[name]
        Gp = G[:, PARENTS[j]]
        self.L[:, j] = np.swapaxes(Gp, -1, -2) @ Gdesired
        G[:, j] = Gdesired

    def to_clip(self, name: str, fps: float) -> Clip:
        J = len(JOINTS)
        q = _continuous(_mat_to_quat(self.L))
        t = np.tile(REST_OFFSETS, (self.F, 1, 1))
        t[:, 0] = self.root
        rest_q = np.zeros((J, 4))
        rest_q[:, 0] = 1.0
        return Clip(name=name, joints=list(JOINTS), parents=PARENTS.copy(),
                    rest_translations=REST_OFFSETS.copy(), rest_rotations=rest_q,
                    rest_scales=np.ones((J, 3)), translations=t, rotations=q,
                    scales=np.ones((self.F, J, 3)), fps=float(fps),
                    contacts={k: np.asarray(v, dtype=bool).copy() for k, v in self.contacts.items()})


def _frame_from_xy(y: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Rotation with columns ``[x, y, x cross y]``; ``x`` is orthogonalized against ``y``. ``(F,3) -> (F,3,3)``."""
    y = _normalize(y)
    x = _normalize(x - np.sum(x * y, axis=-1, keepdims=True) * y)
    z = np.cross(x, y)
    return np.stack([x, y, z], axis=-1)


def _two_bone(root, target, pole, a, b, bend_sign):
    """Analytic two-bone IK for a chain whose rest bones point along -Y.

    Parameters
    ----------
    root : (F,3) float
        Position of the first joint (hip / shoulder).
    target : (F,3) float
        Desired position of the chain's end (ankle / wrist).
    pole : (F,3) float
        Direction the middle joint (knee / elbow) bends toward.
    a, b : float
        Upper and lower bone lengths.
    bend_sign : float
        +1 for a knee (bends toward the pole, shin swings back), -1 for an
        elbow (pole is where the elbow points, forearm swings forward).

    Returns
    -------
    G1, G2 : (F,3,3) float
        Global rotations of the upper and lower bone.
    end : (F,3) float
        Reached end position (equal to ``target`` when it is within reach).
    """
    d = target - root
    c = np.linalg.norm(d, axis=-1)
    dh = d / c[:, None]
    cc = np.clip(c, abs(a - b) + 1e-6, (a + b) * (1.0 - 1e-9))
    cos_a = np.clip((a * a + cc * cc - b * b) / (2.0 * a * cc), -1.0, 1.0)
    sin_a = np.sqrt(1.0 - cos_a * cos_a)
    n = pole - np.sum(pole * dh, axis=-1, keepdims=True) * dh
    nh = _normalize(n)
    mid = root + a * cos_a[:, None] * dh + a * sin_a[:, None] * nh
    end = root + cc[:, None] * dh
    x = bend_sign * np.cross(nh, dh)
    G1 = _frame_from_xy(root - mid, x)
    G2 = _frame_from_xy(mid - end, x)
    return G1, G2, end


def _pose_leg(pose: _Pose, side: str, G, P, ankle, foot_rot) -> None:
    """IK one leg to an ankle target and set the foot's global rotation.

    ``ankle``: (F,3) target; ``foot_rot``: (F,3,3) foot global rotation (its
    +Z is the foot's forward direction, used as the knee pole).
    """
    hip = P[:, _IDX["UpperLeg_" + side]]
    G1, G2, _ = _two_bone(hip, ankle, foot_rot[:, :, 2], _THIGH, _SHIN, +1.0)
    pose.set_global("UpperLeg_" + side, G1, G)
    pose.set_global("LowerLeg_" + side, G2, G)
    pose.set_global("Foot_" + side, foot_rot, G)


def _hip_offsets(Rp: np.ndarray):
    """Hip joint offsets from the pelvis under pelvis rotation ``(F,3,3)``: L, R ``(F,3)``."""
    offL = np.einsum("fab,b->fa", Rp, REST_OFFSETS[_IDX["UpperLeg_L"]])
    offR = np.einsum("fab,b->fa", Rp, REST_OFFSETS[_IDX["UpperLeg_R"]])
    return offL, offR


def _max_pelvis_height(pelvis_xz, off, ankle, reach):
    """Highest pelvis ``y`` (F,) for which a hip at ``pelvis + off`` reaches ``ankle`` within ``reach``."""
    dx = pelvis_xz[:, 0] + off[:, 0] - ankle[:, 0]
    dz = pelvis_xz[:, 1] + off[:, 2] - ankle[:, 2]
    h2 = np.maximum(reach * reach - dx * dx - dz * dz, 1e-6)
    return ankle[:, 1] + np.sqrt(h2) - off[:, 1]


# --------------------------------------------------------------------------
# Motions
# --------------------------------------------------------------------------

#: Heel contact point in the foot joint's frame (meters): on the ground, behind the ankle.
_HEEL_LOCAL = np.array([0.0, -_ANKLE_HEIGHT, -0.05])
_TOE_LOCAL = REST_OFFSETS[_IDX["Toe_L"]].copy()


def _foot_track(c, x, zs, toe_out, period, lift, phases, heel_pitch, toe_pitch):
    """Ankle targets and foot rotations of one foot over a walk.

    The foot cycle (phase ``ph`` in [0, 1)) is: heel rocker (the heel stays on
    the ground while the foot rolls down to flat), flat foot (ankle fixed),
    toe rocker (the toe stays on the ground while the heel rises), swing
    (min-jerk from the toe-off pose to the next heel-strike pose, lifted).

    Parameters
    ----------
    c : (F,) float
        Continuous cycle coordinate; ``floor(c)`` numbers the steps of this foot.
    x : float
        Lateral ankle position.
    zs : callable
        ``zs(k) -> (F,) float``: forward position of the flat ankle in step ``k``.
    toe_out : float
        Foot yaw (radians).
    period : float
        Gait cycle duration (s).
    lift : float
        Extra ankle clearance at mid-swing (m).
    phases : (3,) float
        Ends of the heel rocker, of the flat foot and of the toe rocker.
    heel_pitch, toe_pitch : float
        Toe-up pitch at heel strike and toe-down pitch at toe-off (radians).

    Returns
    -------
    ankle : (F,3) float
    rot : (F,3,3) float
        Foot global rotations (column vectors).
    flat : (F,) bool
        Foot flat on the ground (ankle planted).
    toe : (F,) bool
        Toe planted (flat foot or toe rocker).
    swing : (F,) float
        Swing progress in [0, 1] (0 outside the swing).
    """
    h1, h2, h3 = phases
    F = len(c)
    k = np.floor(c)
    ph = c - k
    Rb = _ry(np.full(F, toe_out))

    def flat_ankle(kk):
        return np.stack([np.full(F, x), np.full(F, _ANKLE_HEIGHT), zs(kk)], axis=-1)

    def rot(pitch_up):
        return Rb @ _rx(-pitch_up)

    def pivot_pose(kk, pitch_up, local):
        """Ankle with the foot pitched about a ground point (``local`` in the foot frame)."""
        A = flat_ankle(kk)
        pivot = A + np.einsum("fab,b->fa", Rb, local)
        return pivot - np.einsum("fab,b->fa", rot(pitch_up), local)

    zero = np.zeros(F)
    # Rocker pitch profiles blend an ease (zero rate at the flat-foot end) with a
    # quadratic (non-zero rate at the swing end), so the ankle leaves and meets
    # the swing with a velocity instead of stopping dead.
    blend = 0.6
    # Heel rocker: pitch falls from heel_pitch to 0.
    u = np.clip(ph / h1, 0.0, 1.0)
    p_heel = heel_pitch * (blend * (1.0 - u) ** 2 + (1.0 - blend) * (1.0 - _min_jerk(u)))
    A_heel = pivot_pose(k, p_heel, _HEEL_LOCAL)
    rate_heel = -2.0 * blend * heel_pitch / (h1 * period)      # at touch-down (rad/s)
    # Flat.
    A_flat = flat_ankle(k)
    # Toe rocker: pitch falls from 0 to -toe_pitch.
    u = np.clip((ph - h2) / (h3 - h2), 0.0, 1.0)
    p_toe = -toe_pitch * (blend * u * u + (1.0 - blend) * _min_jerk(u))
    A_toe = pivot_pose(k, p_toe, _TOE_LOCAL)
    rate_toe = -2.0 * blend * toe_pitch / ((h3 - h2) * period)  # at lift-off (rad/s)
    # Swing: cubic Hermite from the toe-off pose of step k to the heel-strike
    # pose of step k + 1, matching the rockers' velocities, plus a lift bump.
    u = np.clip((ph - h3) / (1.0 - h3), 0.0, 1.0)
    dur = (1.0 - h3) * period
    eps = 1e-6
    A0 = pivot_pose(k, np.full(F, -toe_pitch), _TOE_LOCAL)
    V0 = (pivot_pose(k, np.full(F, -toe_pitch + eps), _TOE_LOCAL) - A0) / eps * rate_toe
    A1 = pivot_pose(k + 1, np.full(F, heel_pitch), _HEEL_LOCAL)
    V1 = (pivot_pose(k + 1, np.full(F, heel_pitch + eps), _HEEL_LOCAL) - A1) / eps * rate_heel
    h00, h10 = 2 * u ** 3 - 3 * u ** 2 + 1, u ** 3 - 2 * u ** 2 + u
    h01, h11 = -2 * u ** 3 + 3 * u ** 2, u ** 3 - u ** 2
    A_swing = (h00[:, None] * A0 + (h10 * dur)[:, None] * V0
               + h01[:, None] * A1 + (h11 * dur)[:, None] * V1)
    A_swing[:, 1] += lift * 16.0 * u * u * (1.0 - u) * (1.0 - u)
    p_swing = (h00 * -toe_pitch + h10 * dur * rate_toe + h01 * heel_pitch + h11 * dur * rate_heel)

    seg = np.select([ph < h1, ph < h2, ph < h3], [0, 1, 2], 3)
    ankle = np.choose(seg[:, None], [A_heel, A_flat, A_toe, A_swing])
    pitch = np.choose(seg, [p_heel, zero, p_toe, p_swing])
    return ankle, rot(pitch), seg == 1, (seg == 1) | (seg == 2), np.where(seg == 3, u, 0.0)


def _walk(fps: float) -> Clip:
    dur = _DURATIONS["walk"]
    F = int(round(dur * fps))
    t = np.arange(F) / fps
    T = 1.5            # gait cycle (s): two steps
    S = 1.3            # stride (m): one foot's advance per cycle
    phases = (0.07, 0.40, 0.62)  # heel rocker | flat | toe rocker | swing (38 %)
    phi0 = 0.1         # left-foot phase at t = 0
    v = S / T
    z0 = -0.5 * v * dur  # walk centred on z = 0
    mid = 0.27         # phase at which the pelvis passes over the flat ankle

    pose = _Pose(F)
    phL = t / T + phi0

    # Pelvis: constant forward speed, sway toward the stance foot, yaw, slight roll.
    # (yaw < 0 brings the left hip forward: when the left foot leads, phase ~0.)
    yaw = _deg(-5.0) * np.cos(2 * np.pi * phL)
    roll = _deg(2.0) * np.cos(2 * np.pi * (phL - mid))
    Rp = _ry(yaw) @ _rz(roll)
    px = 0.022 * np.cos(2 * np.pi * (phL - mid))
    pz = z0 + v * t

    ankles, frots = {}, {}
    for side, off_phase, x, toe_out in (("L", 0.0, 0.10, 6.0), ("R", 0.5, -0.10, -6.0)):
        def zs(k, off_phase=off_phase):
            return z0 + v * T * (k + mid - phi0 - off_phase)
        A, R, flat, toe, _ = _foot_track(phL + off_phase, x, zs, _deg(toe_out), T, 0.06,
                                         phases, _deg(15.0), _deg(35.0))
        ankles[side], frots[side] = A, R
        foot = "Hips/UpperLeg_%s/LowerLeg_%s/Foot_%s" % (side, side, side)
        pose.contacts[foot] = flat
        pose.contacts[foot + "/Toe_" + side] = toe

    # Pelvis height: a bob peaking at mid-stance, lowered smoothly (soft
    # minimum) wherever a leg would otherwise over-extend, so every ankle
    # target -- planted, rocking or swinging -- is reachable exactly.
    target_y = 0.915 + 0.015 * np.cos(4 * np.pi * (phL - mid))
    offL, offR = _hip_offsets(Rp)
    pxz = np.stack([px, pz], axis=-1)
    reach = 0.995 * (_THIGH + _SHIN)
    py = _softmin([target_y,
                   _max_pelvis_height(pxz, offL, ankles["L"], reach),
                   _max_pelvis_height(pxz, offR, ankles["R"], reach)],
                  k=0.004)
    pose.root = np.stack([px, py, pz], axis=-1)
    pose.set("Hips", Rp)

    # Torso: slight forward lean, chest counter-rotates the pelvis, head looks ahead.
    pose.set("Spine", _ry(-0.5 * yaw) @ _rz(-roll) @ _rx(_deg(4.0)))
    pose.set("Chest", _ry(-1.0 * yaw) @ _rx(_deg(1.0)))
    pose.set("Neck", _ry(0.3 * yaw) @ _rx(_deg(-2.0)))
    pose.set("Head", _ry(0.2 * yaw) @ _rx(_deg(-3.0)))

    # Arms swing opposite to the legs.
    swing = np.cos(2 * np.pi * phL)  # +1: left foot leads -> left arm back
    for side, sgn in (("L", 1.0), ("R", -1.0)):
        theta = _deg(18.0) * sgn * swing            # + about X: hand goes back
        fwd = 0.5 * (1.0 - sgn * swing)             # 1 when this arm is forward
        pose.set("Shoulder_" + side, _rz(_deg(sgn * 2.0)))
        pose.set("UpperArm_" + side, _rz(_deg(sgn * 7.0)) @ _rx(theta - _deg(3.0)))
        pose.set("LowerArm_" + side, _rx(-_deg(12.0 + 14.0 * fwd)))
        pose.set("Hand_" + side, _rx(-_deg(5.0)))

    G, P = pose.fk()
    for side in ("L", "R"):
        _pose_leg(pose, side, G, P, ankles[side], frots[side])
    return pose.to_clip("walk", fps)


def _standing_legs(pose: _Pose, feet) -> None:
    """IK both legs to fixed feet: ``feet`` maps side to ((3,) ankle, yaw radians)."""
    G, P = pose.fk()
    for side, (ankle, yaw) in feet.items():
        A = np.tile(np.asarray(ankle, dtype=np.float64), (pose.F, 1))
        R = np.tile(_ry(yaw)[0], (pose.F, 1, 1))
        _pose_leg(pose, side, G, P, A, R)
        foot = "Hips/UpperLeg_%s/LowerLeg_%s/Foot_%s" % (side, side, side)
        pose.contacts[foot] = np.ones(pose.F, bool)
        pose.contacts[foot + "/Toe_" + side] = np.ones(pose.F, bool)


def _twist(fps: float) -> Clip:
    dur = _DURATIONS["twist"]
    F = int(round(dur * fps))
    t = np.arange(F) / fps
    period = 1.5
    w = 2 * np.pi * t / period
    psi = _deg(60.0) * np.sin(w)   # chest yaw in the world
    lag = np.cos(w)                # arms trail the rotation a little

    pose = _Pose(F)
    pose.root = np.stack([0.01 * np.sin(w), 0.925 - 0.006 * np.cos(2 * w),
                          np.zeros(F)], axis=-1)
    pose.set("Hips", _ry(0.12 * psi))
    pose.set("Spine", _ry(0.38 * psi) @ _rx(_deg(2.0)))
    pose.set("Chest", _ry(0.50 * psi))
    pose.set("Neck", _ry(-0.10 * psi))
    pose.set("Head", _ry(-0.10 * psi) @ _rx(_deg(-2.0)))
    for side, sgn in (("L", 1.0), ("R", -1.0)):
        pose.set("Shoulder_" + side, _rz(_deg(sgn * 6.0)))
        pose.set("UpperArm_" + side,
                 _ry(_deg(-12.0) * sgn * lag) @ _rz(_deg(sgn * 78.0)) @ _rx(_deg(-12.0)))
        pose.set("LowerArm_" + side, _rx(-_deg(18.0 + 6.0 * np.sin(w) * sgn)))
        pose.set("Hand_" + side, _rz(_deg(-sgn * 5.0)))
    _standing_legs(pose, {"L": ((0.12, _ANKLE_HEIGHT, 0.0), _deg(8.0)),
                          "R": ((-0.12, _ANKLE_HEIGHT, 0.0), _deg(-8.0))})
    return pose.to_clip("twist", fps)


#: Jab peak times (s) of the punch clip.
PUNCH_TIMES = (0.55, 1.30, 2.05)


def _jab_extension(t: np.ndarray) -> np.ndarray:
    """Left-arm extension in [0, 1], ``(F,) -> (F,)``: fast out, slower back."""
    e = np.zeros_like(t)
    for c in PUNCH_TIMES:
        tau = t - c
        sigma = np.where(tau < 0.0, 0.07, 0.11)
        e += np.exp(-(tau / sigma) ** 2)
    return np.clip(e, 0.0, 1.0)


def _punch(fps: float) -> Clip:
    dur = _DURATIONS["punch"]
    F = int(round(dur * fps))
    t = np.arange(F) / fps
    e = _jab_extension(t)
    bounce = np.sin(2 * np.pi * 1.6 * t)

    pose = _Pose(F)
    # Orthodox stance: pelvis turned so the left side leads; chest turns further on the jab.
    pose.root = np.stack([0.005 * bounce, 0.905 + 0.005 * bounce - 0.008 * e,
                          0.03 * e], axis=-1)
    pelvis_yaw = _deg(-20.0) - _deg(3.0) * e
    spine_yaw = _deg(8.0) - _deg(5.0) * e
    chest_yaw = _deg(7.0) - _deg(10.0) * e
    chest_world = pelvis_yaw + spine_yaw + chest_yaw
    pose.set("Hips", _ry(pelvis_yaw))
    pose.set("Spine", _ry(spine_yaw) @ _rx(_deg(4.0)))
    pose.set("Chest", _ry(chest_yaw) @ _rx(_deg(3.0)))
    pose.set("Neck", _ry(-0.5 * chest_world) @ _rx(_deg(-4.0)))
    pose.set("Head", _ry(-0.5 * chest_world) @ _rx(_deg(-4.0)))
    pose.set("Shoulder_L", _rz(_deg(4.0)) @ _ry(_deg(-8.0) * e))
    pose.set("Shoulder_R", _rz(_deg(-4.0)))

    G, P = pose.fk()
    Gc = G[:, _IDX["Chest"]]

    def chest_dir(v):
        return np.einsum("fab,b->fa", Gc, np.asarray(v, dtype=np.float64))

    # Left wrist target: guard by the chin -> straight jab, in the chest's frame.
    guard_L = np.array([-0.07, 0.0, 0.24])
    jab_L = np.array([-0.05, 0.09, 0.515])
    rel_L = guard_L[None] + e[:, None] * (jab_L - guard_L)[None]
    targets = {"L": (P[:, _IDX["UpperArm_L"]] + np.einsum("fab,fb->fa", Gc, rel_L),
                     chest_dir([0.35, -1.0, -0.2]))}
    targets["R"] = (P[:, _IDX["UpperArm_R"]] + chest_dir([0.08, -0.02, 0.22])
                    + 0.01 * e[:, None] * chest_dir([0.0, 0.0, -1.0]),
                    chest_dir([-0.35, -1.0, -0.2]))
    for side, (wrist, pole) in targets.items():
        G1, G2, _ = _two_bone(P[:, _IDX["UpperArm_" + side]], wrist, pole,
                              _UPPER_ARM, _FOREARM, -1.0)
        pose.set_global("UpperArm_" + side, G1, G)
        pose.set_global("LowerArm_" + side, G2, G)
        pose.set_global("Hand_" + side, G2 @ _rx(_deg(-10.0)), G)
    _standing_legs(pose, {"L": ((0.11, _ANKLE_HEIGHT, 0.16), _deg(-12.0)),
                          "R": ((-0.13, _ANKLE_HEIGHT, -0.16), _deg(-32.0))})
    return pose.to_clip("punch", fps)


def _idle(fps: float) -> Clip:
    dur = _DURATIONS["idle"]
    F = int(round(dur * fps))
    t = np.arange(F) / fps
    breath = np.sin(2 * np.pi * t / 2.5)
    sway = np.sin(2 * np.pi * t / 5.0)

    pose = _Pose(F)
    pose.root = np.stack([0.012 * sway, 0.93 + 0.002 * breath, np.zeros(F)], axis=-1)
    pose.set("Hips", _rz(_deg(1.0) * sway))
    pose.set("Spine", _rz(_deg(-1.0) * sway) @ _rx(_deg(1.0 + 0.7 * breath)))
    pose.set("Chest", _rx(_deg(-0.5 * breath)))
    pose.set("Neck", _ry(_deg(4.0) * sway))
    pose.set("Head", _rx(_deg(-2.0)))
    for side, sgn in (("L", 1.0), ("R", -1.0)):
        pose.set("UpperArm_" + side, _rz(_deg(sgn * 8.0)) @ _rx(_deg(-4.0 + 1.5 * breath)))
        pose.set("LowerArm_" + side, _rx(-_deg(14.0)))
    _standing_legs(pose, {"L": ((0.12, _ANKLE_HEIGHT, 0.0), _deg(8.0)),
                          "R": ((-0.12, _ANKLE_HEIGHT, 0.0), _deg(-8.0))})
    return pose.to_clip("idle", fps)


_GENERATORS = {"walk": _walk, "twist": _twist, "punch": _punch, "idle": _idle}


def clip(name: str, fps: float = 30.0) -> Clip:
    """Generate a procedural motion.

    Parameters
    ----------
    name : str
        ``"walk"`` (3 s straight walk along +Z, 2.6 m, planted feet),
        ``"twist"`` (3 s standing torso twist, chest yaw +-60 deg, arms out),
        ``"punch"`` (2.5 s, three left jabs at :data:`PUNCH_TIMES`) or
        ``"idle"`` (2.5 s relaxed stand).
    fps : float
        Sampling rate; the motion is defined in continuous time, so the
        duration is the same at any rate (``round(duration * fps)`` frames).

    Returns
    -------
    Clip
        Local transforms in the canonical frame (meters, Y-up, facing +Z).
    """
    try:
        gen = _GENERATORS[name]
    except KeyError:
        raise ValueError("unknown clip %r (expected one of %s)" % (name, ", ".join(CLIP_NAMES))) from None
    if not (fps > 0 and math.isfinite(fps)):
        raise ValueError("fps must be positive")
    return gen(float(fps))


def place(c: Clip, yaw_deg: float = 0.0, offset=(0.0, 0.0, 0.0)) -> Clip:
    """Move a clip in the canonical frame (rotation about +Y, then translation).

    The change is made in the root joint's local transform (animation and rest),
    so no Xform is needed on the stage.

    Parameters
    ----------
    c : Clip
    yaw_deg : float
        Rotation about +Y in degrees (180 turns a +Z-facing character to -Z).
    offset : (3,) float
        Translation in meters, applied after the rotation.

    Returns
    -------
    Clip
        A new clip; ``c`` is unchanged.
    """
    R = _ry(_deg(yaw_deg))[0]
    return _transform_root(c, R, np.asarray(offset, dtype=np.float64), 1.0)


def _transform_root(c: Clip, R: np.ndarray, offset: np.ndarray, scale: float) -> Clip:
    """Apply ``p -> scale * (R @ p + offset)`` to the whole motion via the root joint (and scale all translations)."""
    qR = _mat_to_quat(R[None])[0]

    def apply(t, q):
        t = np.array(t, dtype=np.float64, copy=True)
        q = np.array(q, dtype=np.float64, copy=True)
        roots = np.asarray(c.parents) < 0
        t[..., roots, :] = t[..., roots, :] @ R.T + offset
        q[..., roots, :] = _quat_mul(qR, q[..., roots, :])
        return t * scale, q

    t, q = apply(c.translations, c.rotations)
    rt, rq = apply(c.rest_translations, c.rest_rotations)
    q = _continuous(q) if q.ndim == 3 else q
    return replace(c, translations=t, rotations=q, rest_translations=rt, rest_rotations=rq,
                   contacts={k: v.copy() for k, v in c.contacts.items()})


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` of ``(w, x, y, z)`` quaternions (broadcasting)."""
    aw, ax, ay, az = np.moveaxis(np.broadcast_to(a, np.broadcast_shapes(a.shape, b.shape)), -1, 0)
    bw, bx, by, bz = np.moveaxis(np.broadcast_to(b, np.broadcast_shapes(a.shape, b.shape)), -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz,
                     aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw], axis=-1)


# --------------------------------------------------------------------------
# Writing stages
# --------------------------------------------------------------------------

@dataclass(frozen=True)
class Sphere:
    """A sphere obstacle, in the generator's canonical frame (meters, Y-up).

    Attributes
    ----------
    name : str
        Prim name under ``/Obstacles``.
    radius : float
        Radius in meters.
    center : (3,) float or (F,3) float
        Constant centre, or one centre per frame (written as time samples of
        ``xformOp:translate`` at the frames' time codes).
    color : (3,) float
        ``primvars:displayColor``.
    """

    name: str
    radius: float
    center: np.ndarray
    color: tuple = (0.85, 0.32, 0.25)


_UP_TO_Z = _rx(_deg(90.0))[0]  # canonical Y-up -> Z-up: (x, y, z) -> (x, -z, y)


def _axes(up_axis: str) -> np.ndarray:
    up = str(up_axis).upper()
    if up == "Y":
        return np.eye(3)
    if up == "Z":
        return _UP_TO_Z.copy()
    raise ValueError("up_axis must be 'Y' or 'Z', got %r" % (up_axis,))


def _round(a: np.ndarray, sig: int = 6, decimals: int | None = None) -> np.ndarray:
    """Round to ``sig`` significant digits relative to the array's largest magnitude
    (or to fixed ``decimals``), and drop ``-0``."""
    a = np.asarray(a, dtype=np.float64)
    if decimals is not None:
        return np.round(a, decimals) + 0.0
    m = float(np.max(np.abs(a))) if a.size else 0.0
    if m == 0.0:
        return a + 0.0
    decimals = sig - 1 - int(math.floor(math.log10(m)))
    return np.round(a, decimals) + 0.0


def _frame_times(n: int, fps: float, tcps: float) -> np.ndarray:
    return np.arange(n) * (tcps / fps)


def _write_character(stage, root_path: str, c: Clip, mpu: float, axes: np.ndarray,
                     fps: float, tcps: float, skin: dict | None = None) -> None:
    from pxr import Gf, Sdf, UsdSkel, Vt

    if skin is not None:
        _write_skin(stage, root_path, c, mpu, axes, **skin)
    c = _transform_root(c, axes, np.zeros(3), 1.0 / mpu)
    UsdSkel.Root.Define(stage, root_path)
    skel = UsdSkel.Skeleton.Define(stage, root_path + "/Skel")
    anim = UsdSkel.Animation.Define(stage, root_path + "/Skel/Anim")
    joints = Vt.TokenArray(list(c.joints))
    skel.CreateJointsAttr(joints)
    anim.CreateJointsAttr(joints)

    def mats(M):
        M = _round(M, 7)
        return Vt.Matrix4dArray([Gf.Matrix4d(*[float(x) for x in m.reshape(-1)]) for m in M])

    rest_local = np.zeros((c.n_joints, 4, 4))
    rest_local[:, :3, :3] = np.swapaxes(_quat_to_mat(c.rest_rotations), -1, -2) * c.rest_scales[:, :, None]
    rest_local[:, 3, :3] = c.rest_translations
    rest_local[:, 3, 3] = 1.0
    skel.CreateRestTransformsAttr(mats(rest_local))
    skel.CreateBindTransformsAttr(mats(c.rest_world_transforms()))
    binding = UsdSkel.BindingAPI.Apply(skel.GetPrim())
    binding.CreateAnimationSourceRel().SetTargets([Sdf.Path(root_path + "/Skel/Anim")])

    times = _frame_times(c.n_frames, fps, tcps)
    tr = _round(c.translations).astype(np.float32)
    rot = _round(c.rotations[..., [1, 2, 3, 0]], decimals=6).astype(np.float32)  # Vt layout: (x, y, z, w)
    sc = c.scales.astype(np.float16)
    ta, ra, sa = anim.CreateTranslationsAttr(), anim.CreateRotationsAttr(), anim.CreateScalesAttr()
    with Sdf.ChangeBlock():
        for f, tc in enumerate(times):
            ta.Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(tr[f])), float(tc))
            ra.Set(Vt.QuatfArray.FromNumpy(np.ascontiguousarray(rot[f])), float(tc))
            sa.Set(Vt.Vec3hArray.FromNumpy(np.ascontiguousarray(sc[f])), float(tc))


# --------------------------------------------------------------------------
# The bound mesh (a simple skinned body)
# --------------------------------------------------------------------------

#: Body parts of the bound mesh: (joint the part follows, joint its tube runs to or None
#: for a blob beyond the joint, half-width sideways, half-depth front to back (m),
#: extension before its start and past its end (fractions of its length; a blob's
#: length in meters), torso part).
_BODY_PARTS = (
    ("Hips", "Spine", 0.150, 0.100, 0.9, 0.0, True),
    ("Spine", "Chest", 0.155, 0.100, 0.0, 0.0, True),
    ("Chest", "Neck", 0.170, 0.105, 0.0, -0.1, True),
    ("Neck", "Head", 0.050, 0.050, 0.0, 0.0, False),
    ("Head", None, 0.090, 0.100, 0.0, 0.22, False),
    ("Shoulder_L", "UpperArm_L", 0.050, 0.050, 0.0, 0.15, False),
    ("UpperArm_L", "LowerArm_L", 0.050, 0.050, 0.0, 0.0, False),
    ("LowerArm_L", "Hand_L", 0.040, 0.040, 0.0, 0.0, False),
    ("Hand_L", None, 0.035, 0.045, 0.0, 0.16, False),
    ("Shoulder_R", "UpperArm_R", 0.050, 0.050, 0.0, 0.15, False),
    ("UpperArm_R", "LowerArm_R", 0.050, 0.050, 0.0, 0.0, False),
    ("LowerArm_R", "Hand_R", 0.040, 0.040, 0.0, 0.0, False),
    ("Hand_R", None, 0.035, 0.045, 0.0, 0.16, False),
    ("UpperLeg_L", "LowerLeg_L", 0.075, 0.075, 0.0, 0.0, False),
    ("LowerLeg_L", "Foot_L", 0.055, 0.055, 0.0, 0.0, False),
    ("Foot_L", "Toe_L", 0.045, 0.025, 0.1, 0.3, False),
    ("UpperLeg_R", "LowerLeg_R", 0.075, 0.075, 0.0, 0.0, False),
    ("LowerLeg_R", "Foot_R", 0.055, 0.055, 0.0, 0.0, False),
    ("Foot_R", "Toe_R", 0.045, 0.025, 0.1, 0.3, False),
)

#: Fraction of a tube's length over which its far end blends into the next joint.
_BLEND = 0.3


def body_mesh(c: Clip, bulk: float = 1.0, around: int = 8, rings: int = 4):
    """A simple bound body for a clip's rest pose: an elliptic tube per bone (a blob
    beyond the head and hands), smooth weights at the joints.

    Each tube follows the joint it starts at; over its last ``_BLEND`` of length it
    blends linearly into the joint it runs to (half and half at that joint), so the
    skin bends smoothly at elbows and knees.

    Parameters
    ----------
    c : Clip
        Its rest pose (canonical frame, meters) is the bind pose.
    bulk : float
        Scale of the torso's cross-section (1: an average adult; 1.6: a bulky torso,
        much wider than the default 8 cm body radius).
    around, rings : int
        Points around and rings along each part.

    Returns
    -------
    points : (V,3) float
        Bind-pose points, meters, in the clip's frame.
    counts : (T,) int
        Vertices per face (triangles at the caps, quads along).
    indices : (sum(counts),) int
    joints : (V,2) int
        Influencing joints (Skeleton order).
    weights : (V,2) float
        Their weights (sum 1).
    """
    rest = c.rest_world_transforms()
    P = rest[:, 3, :3]
    idx = {t.split("/")[-1]: i for i, t in enumerate(c.joints)}
    side = P[idx["UpperLeg_L"]] - P[idx["UpperLeg_R"]]
    side /= np.linalg.norm(side)
    pts, cnt, ind, jts, wts = [], [], [], [], []
    th = np.linspace(0.0, 2 * np.pi, around, endpoint=False)
    for a_name, b_name, rx, rz, e0, e1, torso in _BODY_PARTS:
        a = idx[a_name]
        if torso:
            rx, rz = rx * bulk, rz * bulk
        if b_name is None:            # a blob beyond a leaf: along its parent bone
            d = P[a] - P[c.parents[a]]
            A, B, b = P[a], P[a] + d / np.linalg.norm(d) * e1, a   # e1: its length (m)
            e1 = 0.0
        else:
            b = idx[b_name]
            A, B = P[a], P[b]
        axis = B - A
        L = np.linalg.norm(axis)
        ax = axis / L
        u = side - (side @ ax) * ax
        if np.linalg.norm(u) < 1e-6:
            u = np.array([0.0, 1.0, 0.0]) - ax[1] * ax
        u /= np.linalg.norm(u)
        v = np.cross(ax, u)
        t = np.linspace(-e0, 1.0 + e1, rings)
        base = sum(len(p) for p in pts)
        ring = (A + np.outer(t, axis))[:, None, :] + (rx * np.cos(th))[None, :, None] * u \
            + (rz * np.sin(th))[None, :, None] * v                         # (rings,around,3)
        cap0 = A - e0 * axis - 0.5 * min(rx, rz) * ax
        cap1 = A + (1 + e1) * axis + 0.5 * min(rx, rz) * ax
        part = np.concatenate([ring.reshape(-1, 3), [cap0, cap1]])
        tt = np.concatenate([np.repeat(t, around), [t[0], t[-1]]])
        wb = np.clip((tt - (1.0 - _BLEND)) / _BLEND, 0.0, 1.0) * 0.5 if b != a else 0 * tt
        pts.append(part)
        jts.append(np.stack([np.full(len(part), a), np.full(len(part), b)], axis=1))
        wts.append(np.stack([1.0 - wb, wb], axis=1))
        r = lambda i, k: base + i * around + (k % around)  # noqa: E731
        for i in range(rings - 1):
            for k in range(around):
                cnt.append(4)
                ind += [r(i, k), r(i, k + 1), r(i + 1, k + 1), r(i + 1, k)]
        c0, c1 = base + rings * around, base + rings * around + 1
        for k in range(around):
            cnt.append(3)
            ind += [c0, r(0, k + 1), r(0, k)]
            cnt.append(3)
            ind += [c1, r(rings - 1, k), r(rings - 1, k + 1)]
    return (np.concatenate(pts), np.array(cnt, np.int64), np.array(ind, np.int64),
            np.concatenate(jts).astype(np.int64), np.concatenate(wts))


def _write_skin(stage, root_path: str, c: Clip, mpu: float, axes: np.ndarray, bulk: float,
                around: int = 8, rings: int = 4, pieces: int = 1) -> None:
    """Bind :func:`body_mesh` to ``root_path``'s Skeleton (``skel:joints`` naming only the
    joints it uses, ``primvars:skel:jointIndices`` / ``jointWeights``,
    ``geomBindTransform``), as one Mesh ``Body`` or split into ``pieces`` Meshes."""
    from pxr import Gf, Sdf, UsdGeom, UsdSkel, Vt

    pts, cnt, ind, jts, wts = body_mesh(c, bulk, around, rings)
    pts = _round(pts @ axes.T / mpu)
    used = np.unique(jts)
    local = np.searchsorted(used, jts)
    starts = np.concatenate([[0], np.cumsum(cnt)[:-1]])
    face_of = np.array_split(np.arange(len(cnt)), pieces)
    skel_path = Sdf.Path(root_path + "/Skel")
    for n, faces in enumerate(face_of):
        if not len(faces):
            continue
        fi = np.concatenate([ind[starts[f]:starts[f] + cnt[f]] for f in faces])
        keep, remap = np.unique(fi, return_inverse=True)
        name = "Body" if pieces == 1 else f"Body_{n:02d}"
        mesh = UsdGeom.Mesh.Define(stage, f"{root_path}/{name}")
        mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(pts[keep].astype(np.float32)))
        mesh.CreateFaceVertexCountsAttr(Vt.IntArray([int(x) for x in cnt[faces]]))
        mesh.CreateFaceVertexIndicesAttr(Vt.IntArray([int(x) for x in remap]))
        lo, hi = pts[keep].min(axis=0), pts[keep].max(axis=0)
        mesh.CreateExtentAttr(Vt.Vec3fArray([Gf.Vec3f(*map(float, lo)), Gf.Vec3f(*map(float, hi))]))
        mesh.CreateDisplayColorAttr(Vt.Vec3fArray([Gf.Vec3f(0.75, 0.72, 0.68)]))
        b = UsdSkel.BindingAPI.Apply(mesh.GetPrim())
        b.CreateSkeletonRel().SetTargets([skel_path])
        b.CreateJointsAttr(Vt.TokenArray([c.joints[j] for j in used]))
        b.CreateJointIndicesPrimvar(False, 2).Set(Vt.IntArray([int(x) for x in local[keep].ravel()]))
        b.CreateJointWeightsPrimvar(False, 2).Set(
            Vt.FloatArray([float(x) for x in np.round(wts[keep], 6).ravel()]))
        b.CreateGeomBindTransformAttr(Gf.Matrix4d(1.0))


def _write_spheres(stage, spheres: Sequence[Sphere], mpu: float, axes: np.ndarray,
                   fps: float, tcps: float) -> None:
    from pxr import Gf, Sdf, UsdGeom, Vt

    UsdGeom.Scope.Define(stage, "/Obstacles")
    for sph in spheres:
        g = UsdGeom.Sphere.Define(stage, "/Obstacles/" + sph.name)
        r = float(_round(np.array([sph.radius / mpu]))[0])
        g.CreateRadiusAttr(r)
        g.CreateExtentAttr(Vt.Vec3fArray([Gf.Vec3f(-r, -r, -r), Gf.Vec3f(r, r, r)]))
        g.CreateDisplayColorAttr(Vt.Vec3fArray([Gf.Vec3f(*[float(x) for x in sph.color])]))
        op = g.AddTranslateOp()
        center = np.asarray(sph.center, dtype=np.float64)
        pts = _round(center.reshape(-1, 3) @ axes.T / mpu)
        if center.ndim == 1:
            op.Set(Gf.Vec3d(*[float(x) for x in pts[0]]))
        else:
            times = _frame_times(len(pts), fps, tcps)
            with Sdf.ChangeBlock():
                for p, tc in zip(pts, times):
                    op.Set(Gf.Vec3d(*[float(x) for x in p]), float(tc))


def write_stage(path, characters, meters_per_unit: float = 1.0, up_axis: str = "Y",
                fps: float | None = None, tcps: float | None = None,
                obstacles: Sequence[Sphere] = (), default_prim: str | None = None,
                skin: dict | None = None):
    """Write one or more characters (and sphere obstacles) to a new stage.

    Parameters
    ----------
    path : str or Path
        Output layer (``.usda`` for text). Overwritten if it exists.
    characters : sequence of (str, Clip)
        Root prim name and clip per character: each becomes a SkelRoot
        ``/<name>`` with Skeleton ``/<name>/Skel`` and SkelAnimation
        ``/<name>/Skel/Anim``. Frame ``i`` is written at time code
        ``i * tcps / fps``.
    meters_per_unit : float
        Stage units; all translations, radii and extents are divided by it.
    up_axis : {"Y", "Z"}
        For ``"Z"`` the canonical Y-up motion (and obstacles) are rotated +90
        deg about X, in the root joint's data.
    fps : float, optional
        ``framesPerSecond``; default: the first clip's ``fps``.
    tcps : float, optional
        ``timeCodesPerSecond``; default: ``fps``.
    obstacles : sequence of Sphere
        Written as ``UsdGeom.Sphere`` prims under the Scope ``/Obstacles``.
    default_prim : str, optional
        Default: the first character's name.
    skin : dict, optional
        Bind a mesh to every character (:func:`body_mesh`; keys ``bulk``, ``around``,
        ``rings``, ``pieces``); default: no mesh.

    Returns
    -------
    pxr.Usd.Stage
        The in-memory stage that was exported.
    """
    from pxr import Usd, UsdGeom

    characters = list(characters)
    if not characters:
        raise ValueError("write_stage needs at least one character")
    if not meters_per_unit > 0:
        raise ValueError("meters_per_unit must be positive")
    axes = _axes(up_axis)
    fps = float(characters[0][1].fps if fps is None else fps)
    tcps = float(fps if tcps is None else tcps)
    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageMetersPerUnit(stage, float(meters_per_unit))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z if str(up_axis).upper() == "Z" else UsdGeom.Tokens.y)
    stage.SetTimeCodesPerSecond(tcps)
    stage.SetFramesPerSecond(fps)
    n = max([c.n_frames for _, c in characters]
            + [len(np.atleast_2d(s.center)) for s in obstacles if np.ndim(s.center) == 2])
    stage.SetStartTimeCode(0.0)
    stage.SetEndTimeCode(float(_frame_times(n, fps, tcps)[-1]))
    for name, c in characters:
        _write_character(stage, "/" + name, c, float(meters_per_unit), axes, fps, tcps, skin)
    if obstacles:
        _write_spheres(stage, obstacles, float(meters_per_unit), axes, fps, tcps)
    stage.SetDefaultPrim(stage.GetPrimAtPath("/" + (default_prim or characters[0][0])))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    stage.GetRootLayer().Export(str(path))
    return stage


def write_clip_stage(path, clip: Clip, meters_per_unit: float = 1.0, up_axis: str = "Y",
                     fps: float | None = None, tcps: float | None = None,
                     obstacles: Sequence[Sphere] = (), skin: dict | None = None):
    """Write one character as SkelRoot ``/Character`` (defaultPrim) plus obstacles.

    Parameters
    ----------
    path : str or Path
        Output layer.
    clip : Clip
        The motion (canonical frame, meters).
    meters_per_unit : float
        Stage units (0.01 for centimeters).
    up_axis : {"Y", "Z"}
    fps : float, optional
        ``framesPerSecond``; default ``clip.fps`` (30 for :func:`clip`'s
        default). One sample is written per clip frame, at time code
        ``i * tcps / fps``.
    tcps : float, optional
        ``timeCodesPerSecond``; default ``fps``.
    obstacles : sequence of Sphere
        Centres in meters in the canonical frame (converted like the joints).
    skin : dict, optional
        A bound mesh (see :func:`write_stage`).

    Returns
    -------
    pxr.Usd.Stage
    """
    return write_stage(path, [("Character", clip)], meters_per_unit=meters_per_unit,
                       up_axis=up_axis, fps=fps, tcps=tcps, obstacles=obstacles, skin=skin)


# --------------------------------------------------------------------------
# Bundled samples
# --------------------------------------------------------------------------

#: Sample names; ``samples/<name>.usda`` is written by :func:`write_sample`.
SAMPLE_NAMES = ("walk_still_sphere", "twist_two_spheres", "punch_moving_sphere",
                "attack_two_characters")

#: Attacker placement in the attack sample: facing -Z toward the defender.
ATTACKER_YAW = 180.0
ATTACKER_OFFSET = (-0.06, 0.0, 0.70)


def sample_spheres(name: str, n_frames: int, fps: float) -> list:
    """The obstacles of a bundled sample (canonical frame, meters).

    Parameters
    ----------
    name : str
        One of :data:`SAMPLE_NAMES`.
    n_frames : int
        Frames of the sample's clip (for moving spheres).
    fps : float

    Returns
    -------
    list of Sphere
    """
    t = np.arange(n_frames) / float(fps)
    if name == "walk_still_sphere":
        # Still, at shoulder height just outside the left shoulder's path.
        return [Sphere("Ball", 0.25, np.array([0.45, 1.40, 0.0]))]
    if name == "twist_two_spheres":
        # A: front-left above the arms, drifting inward; B: back-right, drifting inward.
        a = np.stack([0.90 - 0.20 * t, np.full_like(t, 1.50), np.full_like(t, 0.40)], axis=-1)
        b = np.stack([-0.95 + 0.22 * t, np.full_like(t, 1.38), np.full_like(t, -0.60)], axis=-1)
        return [Sphere("BallA", 0.15, a), Sphere("BallB", 0.18, b, color=(0.25, 0.45, 0.85))]
    if name == "punch_moving_sphere":
        # Crosses in front of the face, right to left, over the second jab.
        x = 0.10 + 0.30 * (PUNCH_TIMES[1] - t)
        c = np.stack([x, np.full_like(t, 1.50), np.full_like(t, 0.50)], axis=-1)
        return [Sphere("Ball", 0.15, c)]
    if name == "attack_two_characters":
        return []
    raise ValueError("unknown sample %r" % (name,))


#: The bound mesh of the bundled samples' characters (:func:`body_mesh`).
SAMPLE_SKIN = {"bulk": 1.0}


def write_sample(name: str, path):
    """Write one bundled sample stage.

    Parameters
    ----------
    name : str
        ``"walk_still_sphere"`` (walk, one still sphere by the left shoulder;
        cm, Y-up, 30 fps), ``"twist_two_spheres"`` (twist, two moving spheres;
        m, Z-up, 30 fps), ``"punch_moving_sphere"`` (punch, one sphere
        crossing the jab; m, Y-up, 24 fps) or ``"attack_two_characters"``
        (``/Defender`` idle at the origin, ``/Attacker`` jabbing at its
        head/chest; m, Y-up, 30 fps). Every character has a bound mesh
        (:func:`body_mesh`, :data:`SAMPLE_SKIN`).
    path : str or Path
        Output ``.usda``.

    Returns
    -------
    pxr.Usd.Stage
    """
    if name == "walk_still_sphere":
        c = clip("walk", 30.0)
        return write_clip_stage(path, c, meters_per_unit=0.01, up_axis="Y",
                                obstacles=sample_spheres(name, c.n_frames, c.fps), skin=SAMPLE_SKIN)
    if name == "twist_two_spheres":
        c = clip("twist", 30.0)
        return write_clip_stage(path, c, meters_per_unit=1.0, up_axis="Z",
                                obstacles=sample_spheres(name, c.n_frames, c.fps), skin=SAMPLE_SKIN)
    if name == "punch_moving_sphere":
        c = clip("punch", 24.0)
        return write_clip_stage(path, c, meters_per_unit=1.0, up_axis="Y",
                                obstacles=sample_spheres(name, c.n_frames, c.fps), skin=SAMPLE_SKIN)
    if name == "attack_two_characters":
        attacker = place(clip("punch", 30.0), ATTACKER_YAW, ATTACKER_OFFSET)
        defender = clip("idle", 30.0)
        return write_stage(path, [("Defender", defender), ("Attacker", attacker)],
                           meters_per_unit=1.0, up_axis="Y", default_prim="Defender",
                           skin=SAMPLE_SKIN)
    raise ValueError("unknown sample %r (expected one of %s)" % (name, ", ".join(SAMPLE_NAMES)))


def write_sphere_shot(path, motion_path, info, centres, radius_m, times=None) -> Path:
    """A shot stage in the shared shots' form: a motion sublayered untouched, plus
    one sphere ``/Obstacles/S0``, still or with translate time samples.

    Parameters
    ----------
    path : str or Path
        The ``.usda`` to write.
    motion_path : str or Path
        The stage to sublayer (by absolute path).
    info : usdlattice.usd.read.StageInfo
        The motion's units, up axis, time codes per second and start/end, which
        the shot repeats.
    centres : (k,3) float
        Sphere centres in meters, in stage axes: one for a still sphere, one
        per time in ``times`` for a moving one.
    radius_m : float
    times : (k,) float, optional
        Time codes of the centres (needed when ``k > 1``).

    Returns
    -------
    Path
    """
    mpu = float(info.meters_per_unit)
    centres = np.asarray(centres, dtype=float).reshape(-1, 3) / mpu
    lines = ["#usda 1.0", "(",
             f"    subLayers = [@{Path(motion_path).resolve()}@]",
             f"    metersPerUnit = {mpu!r}", f'    upAxis = "{info.up_axis}"',
             f"    timeCodesPerSecond = {float(info.tcps)!r}",
             f"    startTimeCode = {float(info.start)!r}", f"    endTimeCode = {float(info.end)!r}",
             ")", "",
             'def Scope "Obstacles"', "{", '    def Sphere "S0"', "    {",
             f"        double radius = {float(radius_m / mpu)!r}"]
    if len(centres) == 1:
        c = [float(v) for v in centres[0]]
        lines.append(f"        double3 xformOp:translate = ({c[0]!r}, {c[1]!r}, {c[2]!r})")
    else:
        lines.append("        double3 xformOp:translate.timeSamples = {")
        for t, c in zip(times, centres):
            c = [float(v) for v in c]
            lines.append(f"            {float(t)!r}: ({c[0]!r}, {c[1]!r}, {c[2]!r}),")
        lines.append("        }")
    lines += ['        uniform token[] xformOpOrder = ["xformOp:translate"]', "    }", "}", ""]
    path = Path(path)
    path.write_text("\n".join(lines))
    return path


def write_spheres_shot(path, motion_path, info, spheres) -> Path:
    """Like :func:`write_sphere_shot` with several spheres ``/Obstacles/S0``, ``S1``, ...

    Parameters
    ----------
    spheres : list of (centres (k,3) float, times (k,) float or None, radius_m float)
        Per sphere, as :func:`write_sphere_shot` takes them (meters, stage axes).
    """
    path = Path(path)
    text = write_sphere_shot(path, motion_path, info, spheres[0][0], spheres[0][2],
                             spheres[0][1]).read_text()
    head, body = text.split('def Scope "Obstacles"', 1)
    prims = []
    for i, (centres, times, radius_m) in enumerate(spheres):
        one = write_sphere_shot(path, motion_path, info, centres, radius_m, times).read_text()
        sphere = one.split('    def Sphere "S0"', 1)[1].rsplit("}", 1)[0]
        prims.append(f'    def Sphere "S{i}"' + sphere)
    path.write_text(head + 'def Scope "Obstacles"\n{\n' + "".join(prims) + "}\n")
    return path
