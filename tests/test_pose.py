"""Invariants of the deform and pose stages (no USD)."""
import numpy as np
import pytest

from usdlattice.solve.body import joint_classes
from usdlattice.solve.lattice import build, deform_points
from usdlattice.solve.pose import (compose, decompose, kabsch, local_from_world, matrix_to_quat,
                             quat_to_matrix, refit, swing)


def _chain_world(F=12, seed=0):
    """A small branching skeleton moving over F frames: world matrices (meters)."""
    rng = np.random.default_rng(seed)
    parents = np.array([-1, 0, 1, 2, 1, 4, 0, 6, 7])
    offsets = np.array([[0, 0.9, 0], [0, 0.3, 0], [0.2, 0.1, 0], [0.3, 0, 0], [-0.2, 0.1, 0],
                        [-0.3, 0, 0], [0.1, -0.1, 0], [0, -0.4, 0.02], [0, -0.4, 0]], float)
    J = len(parents)
    W = np.zeros((F, J, 4, 4))
    for f in range(F):
        for j in range(J):
            ax = rng.normal(size=3)
            ax /= np.linalg.norm(ax)
            ang = 0.3 * np.sin(0.4 * f + j)
            q = np.r_[np.cos(ang / 2), np.sin(ang / 2) * ax]
            t = offsets[j] + (np.array([0.05 * f, 0, 0]) if j == 0 else 0)
            L = compose(t[None], q[None], np.ones((1, 3)))[0]
            W[f, j] = L if parents[j] < 0 else L @ W[f, parents[j]]
    return W, parents


def _bone_lengths(P, parents):
    return np.stack([np.linalg.norm(P[:, j] - P[:, p], axis=-1)
                     for j, p in enumerate(parents) if p >= 0], axis=1)


def test_quaternion_round_trip():
    rng = np.random.default_rng(1)
    q = rng.normal(size=(200, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q2 = matrix_to_quat(quat_to_matrix(q))
    assert np.allclose(np.abs(np.einsum("ij,ij->i", q, q2)), 1.0, atol=1e-12)


def test_decompose_compose_round_trip_with_negative_scale():
    rng = np.random.default_rng(2)
    q = rng.normal(size=(50, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    s = rng.uniform(0.5, 2.0, size=(50, 3))
    s[::3, 0] *= -1
    t = rng.normal(size=(50, 3))
    M = compose(t, q, s)
    t2, q2, s2 = decompose(M)
    assert np.allclose(compose(t2, q2, s2), M, atol=1e-12)


def test_identity_deformation_leaves_every_pose_unchanged():
    W, parents = _chain_world()
    P = W[:, :, 3, :3]
    chained, _ = joint_classes(P, parents)
    W2 = refit(W, P.copy(), parents, chained)
    assert np.abs(W2 - W).max() < 1e-12


def test_identity_lattice_maps_points_to_themselves():
    W, _ = _chain_world()
    P = W[:, :, 3, :3]
    lat = build(P.reshape(-1, 3).min(0), P.reshape(-1, 3).max(0), 0.1, 1, P[..., 1].min(), 0.08)
    Q = deform_points(lat, lat.vertices(), P)
    assert np.abs(Q - P).max() < 1e-12


def test_rigid_lattice_translation_translates_root_and_keeps_pose():
    W, parents = _chain_world()
    P = W[:, :, 3, :3]
    lat = build(P.reshape(-1, 3).min(0), P.reshape(-1, 3).max(0), 0.1, 1, P[..., 1].min(), 0.08)
    shift = np.array([0.12, -0.03, 0.07])
    Q = deform_points(lat, lat.vertices() + shift, P)
    chained, _ = joint_classes(P, parents)
    W2 = refit(W, Q, parents, chained)
    assert np.allclose(W2[:, 0, 3, :3], P[:, 0] + shift, atol=1e-12)
    assert np.allclose(W2[:, :, 3, :3], P + shift, atol=1e-10)
    assert np.allclose(W2[:, :, :3, :3], W[:, :, :3, :3], atol=1e-10)


def test_bone_lengths_are_preserved_under_random_targets():
    W, parents = _chain_world()
    P = W[:, :, 3, :3]
    rng = np.random.default_rng(3)
    Q = P + rng.normal(scale=0.05, size=P.shape)
    chained, _ = joint_classes(P, parents)
    W2 = refit(W, Q, parents, chained)
    assert np.abs(_bone_lengths(W2[:, :, 3, :3], parents) - _bone_lengths(P, parents)).max() < 1e-12
    # the rotations stay rotations (times the original unit scales)
    R = W2[:, :, :3, :3]
    assert np.allclose(R @ np.swapaxes(R, -1, -2), np.eye(3), atol=1e-10)


def test_refit_reproduces_reachable_target_directions():
    """Targets made by rotating each bone (reachable): the refit hits every joint."""
    W, parents = _chain_world()
    P = W[:, :, 3, :3]
    chained, _ = joint_classes(P, parents)
    # a reachable pose: another frame set of the same skeleton, translated
    W_other, _ = _chain_world(seed=7)
    Q = W_other[:, :, 3, :3]
    W2 = refit(W, Q, parents, chained)
    assert np.abs(W2[:, :, 3, :3] - Q).max() < 1e-9


def test_swing_and_kabsch_hit_their_targets():
    rng = np.random.default_rng(4)
    u = rng.normal(size=(100, 3))
    w = rng.normal(size=(100, 3))
    R = swing(u, w)
    out = np.einsum("fij,fj->fi", R, u)
    assert np.allclose(out / np.linalg.norm(out, axis=1, keepdims=True),
                       w / np.linalg.norm(w, axis=1, keepdims=True), atol=1e-10)
    # opposite vectors
    R = swing(u, -u)
    assert np.allclose(np.einsum("fij,fj->fi", R, u), -u, atol=1e-9)
    Rt = quat_to_matrix(np.tile([np.cos(0.4), 0, np.sin(0.4), 0], (5, 1)))
    U = rng.normal(size=(5, 4, 3))
    Wv = np.einsum("fij,fnj->fni", Rt, U)
    assert np.allclose(kabsch(U, Wv), Rt, atol=1e-10)


def test_local_from_world_inverts_forward_kinematics():
    W, parents = _chain_world()
    L = local_from_world(W, np.broadcast_to(np.eye(4), (W.shape[0], 4, 4)), parents)
    W2 = np.empty_like(W)
    for j, p in enumerate(parents):
        W2[:, j] = L[:, j] if p < 0 else L[:, j] @ W2[:, p]
    assert np.abs(W2 - W).max() < 1e-12


# --------------------------------------------------------------------------- plants
def _leg(F=11, sideways=0.0):
    """Hip (0), knee (1), ankle (2): the ankle planted at the origin, the hip
    walking over it from x -0.15 to 0.15 at height 0.95 (legs 0.5 + 0.5 m); in
    the "refit" pose the hip is moved ``sideways`` along z. The hip reaches the
    foot moved within about 0.25 m sideways of its path."""
    t = np.linspace(-0.15, 0.15, F)
    def mats(z):
        W = np.tile(np.eye(4), (F, 3, 1, 1))
        W[:, 0, 3, :3] = np.stack([t, np.full(F, 0.95), np.full(F, z)], axis=1)
        # knee: bent forward, 0.5 from the hip and from the ankle
        H = W[:, 0, 3, :3]
        mid = H / 2
        d = np.linalg.norm(H, axis=1)
        off = np.sqrt(np.maximum(0.25 - (d / 2) ** 2, 0))
        perp = np.stack([np.full(F, 1.0), -H[:, 0] / H[:, 1], np.zeros(F)], axis=1)
        perp /= np.linalg.norm(perp, axis=1, keepdims=True)
        W[:, 1, 3, :3] = mid + off[:, None] * perp
        W[:, 2, 3, :3] = 0.0
        return W
    return mats(0.0), mats(sideways)


def test_plant_moves_where_the_moved_hip_reaches_it():
    from usdlattice.solve.ik import plant_offsets

    W_src, W = _leg(sideways=0.4)
    plants = np.ones((11, 1), bool)
    push = np.zeros((11, 3, 3))
    off = plant_offsets(W, W_src, push, [(0, 1, 2)], plants, up=1)
    o = off[:, 0]
    assert np.allclose(o, o[0])                 # one offset for the whole plant
    assert o[0, 1] == 0.0 and o[0, 2] > 0.1      # in the ground plane, toward the hip
    reach = np.maximum(np.linalg.norm(W_src[:, 0, 3, :3], axis=1), 0.995)
    dist = np.linalg.norm(W[:, 0, 3, :3] - o, axis=1)
    assert np.all(dist <= reach + 1e-6)


def test_pushed_plant_takes_the_push_and_reports_its_shortfall():
    from usdlattice.solve.ik import plant_offsets

    W_src, W = _leg()
    plants = np.ones((11, 1), bool)
    push = np.zeros((11, 3, 3))
    push[:, 2] = [0.0, 0.0, 0.04]               # an obstacle beside the foot
    short = np.zeros((11, 1, 3))
    off = plant_offsets(W, W_src, push, [(0, 1, 2)], plants, 1, None, short)
    assert np.allclose(off[:, 0], [0.0, 0.0, 0.04], atol=1e-9)   # reachable: all of it
    assert not short.any()
    push[:, 2] = [0.0, 0.0, 0.6]                 # farther than the leg reaches
    off = plant_offsets(W, W_src, push, [(0, 1, 2)], plants, 1, None, short)
    o = off[0, 0]
    assert 0.2 < o[2] < 0.3                      # as far as the hip reaches
    assert np.allclose(short[:, 0], [0.0, 0.0, 0.6 - o[2]], atol=1e-9)  # along the push


def test_unmoved_plant_stays_exactly():
    from usdlattice.solve.ik import plant_offsets

    W_src, W = _leg()
    off = plant_offsets(W, W_src, np.zeros((11, 3, 3)), [(0, 1, 2)], np.ones((11, 1), bool), 1)
    assert not off.any()


def test_plants_a_few_frames_apart_take_one_offset_where_the_foot_cannot_jump():
    """Two plants of one foot 2 frames (a twentieth of a second) apart, the second pushed
    4 cm sideways: the foot would have to cover 4 cm in 0.05 s, 0.8 m/s. With the
    performer's fastest joint at 0.5 m/s both plants take one offset (the gap cannot carry
    the difference); at 2 m/s, or without ``jump_speed``, each keeps its own."""
    from usdlattice.solve.ik import plant_offsets

    W_src, W = _leg()
    plants = np.ones((11, 1), bool)
    plants[4:6] = False                          # the foot lifted for two frames
    push = np.zeros((11, 3, 3))
    push[6:, 2] = [0.0, 0.0, 0.04]               # the second plant pushed aside
    secs = np.arange(11) / 60.0
    own = plant_offsets(W, W_src, push, [(0, 1, 2)], plants, 1)
    assert not own[:4, 0].any() and np.allclose(own[6:, 0], [0.0, 0.0, 0.04])
    fast = plant_offsets(W, W_src, push, [(0, 1, 2)], plants, 1, secs=secs, jump_speed=2.0)
    np.testing.assert_array_equal(fast, own)
    one = plant_offsets(W, W_src, push, [(0, 1, 2)], plants, 1, secs=secs, jump_speed=0.5)
    o = one[plants[:, 0], 0]
    assert np.allclose(o, o[0]) and np.allclose(o[0], [0.0, 0.0, 0.04])


def _leg_moving_hip(F=11, shift=None):
    """The _leg source, and a pose whose hip is moved by ``shift`` (F,3) with the leg."""
    W_src, _ = _leg(F)
    W = W_src.copy()
    W[:, :, 3, :3] += shift[:, None, :]
    return W_src, W


def test_hip_hold_brings_a_carried_hip_back_within_reach_at_its_height():
    from usdlattice.solve.ik import hip_hold

    F = 11
    shift = np.zeros((F, 3))
    shift[:, 2] = np.linspace(0.0, 0.5, F)      # an obstacle carries the hip sideways
    W_src, W = _leg_moving_hip(F, shift)
    beta = np.ones((F, 1))
    d = hip_hold(W, W_src, [(0, 1, 2)], beta, up=1, slack=0.02)
    L = 1.0
    ext = np.linalg.norm(W_src[:, 0, 3, :3] - W_src[:, 2, 3, :3], axis=1)
    reach = np.maximum(np.minimum(ext + 0.02 * L, 0.995 * L), ext)
    H = W[:, 0, 3, :3] + d
    dist = np.linalg.norm(H - W_src[:, 2, 3, :3], axis=1)
    assert np.all(dist <= reach + 1e-6)                  # every frame reaches its plant
    assert np.abs(d[:, 1]).max() < 1e-12                 # the hips keep their height
    far = np.linalg.norm(W[:, 0, 3, :3] - W_src[:, 2, 3, :3], axis=1) > reach + 1e-9
    assert far.sum() >= 3 and np.all(np.abs(d[~far]) < 1e-12)   # only where out of reach
    # no farther than the move it takes back
    assert np.all(np.linalg.norm(d, axis=1) <= np.linalg.norm(shift, axis=1) + 1e-12)
    # the hold follows the plant weights: none where the foot is not planted
    beta[:5] = 0.0
    d2 = hip_hold(W, W_src, [(0, 1, 2)], beta, up=1, slack=0.02)
    assert not d2[:5].any() and np.allclose(d2[5:], d[5:])


def test_hip_hold_leaves_a_reachable_pose_alone():
    from usdlattice.solve.ik import hip_hold

    shift = np.zeros((11, 3))
    shift[:, 2] = 0.05
    W_src, W = _leg_moving_hip(11, shift)
    # 5 cm aside the leg still reaches within 2 % more stretch than the source's
    assert not hip_hold(W, W_src, [(0, 1, 2)], np.ones((11, 1)), up=1, slack=0.02).any()


def test_hip_hold_lets_the_hips_down_before_holding_them_back():
    """A hip carried 0.3 m sideways over a foot planted 0.95 m below it (legs 0.5 + 0.5
    m): out of reach at its height, it is held back in the ground plane. With ``drop``
    (4 % of the 1 m leg) it first comes down, the knee bending: where 4 cm lower reaches
    the plant it only comes down, elsewhere 4 cm down and held back for the rest, less
    far than without; never deeper than the allowance. Without ``drop`` the hips keep
    their height (the test above)."""
    from usdlattice.solve.ik import hip_hold

    F = 11
    shift = np.zeros((F, 3))
    shift[:, 2] = np.linspace(0.0, 0.4, F)
    W_src, W = _leg_moving_hip(F, shift)
    beta = np.ones((F, 1))
    flat = hip_hold(W, W_src, [(0, 1, 2)], beta, up=1, slack=0.02)
    low = hip_hold(W, W_src, [(0, 1, 2)], beta, up=1, slack=0.02, drop=0.04)
    ext = np.linalg.norm(W_src[:, 0, 3, :3] - W_src[:, 2, 3, :3], axis=1)
    reach = np.maximum(np.minimum(ext + 0.02, 0.995), ext)
    dist = np.linalg.norm(W[:, 0, 3, :3] + low - W_src[:, 2, 3, :3], axis=1)
    assert np.all(dist <= reach + 1e-6)                   # every frame reaches its plant
    assert np.all(low[:, 1] >= -0.04 - 1e-12)             # no deeper than the allowance
    held = np.abs(flat[:, 2]) > 1e-9
    assert held.sum() >= 4
    assert np.all(low[held, 1] < 0.0)                      # it came down where held
    # held back in the ground plane by less (none at all where coming down reached)
    assert np.all(np.abs(low[held, 2]) < np.abs(flat[held, 2]))
    assert np.abs(low[:, 2]).max() < np.abs(flat[:, 2]).max() - 0.02
    only_down = held & (np.abs(low[:, 2]) < 1e-12)
    assert only_down.any() and np.all(low[only_down, 1] > -0.04)
    assert not low[~held].any()                           # reachable frames untouched


def test_a_plant_stays_where_the_hip_let_down_reaches_it():
    """The hip 0.3 m aside of its plant (the _leg pose): at its height the plant moves
    toward it; where the hip may come down 4 % of the leg, less far, and by no more than
    the hip lacks at that lower height."""
    from usdlattice.solve.ik import plant_offsets

    W_src, W = _leg(sideways=0.3)
    plants = np.ones((11, 1), bool)
    push = np.zeros((11, 3, 3))
    flat = plant_offsets(W, W_src, push, [(0, 1, 2)], plants, up=1)[0, 0]
    low = plant_offsets(W, W_src, push, [(0, 1, 2)], plants, up=1, drop=0.04)[0, 0]
    assert flat[2] > 0.05 and 0.0 <= low[2] < flat[2] - 0.02
    reach = np.maximum(np.linalg.norm(W_src[:, 0, 3, :3], axis=1), 0.995)
    H = W[:, 0, 3, :3] - [0.0, 0.04, 0.0]
    assert np.all(np.linalg.norm(H - low, axis=1) <= reach + 1e-6)


def test_a_plant_under_a_fading_detour_starts_from_its_mean_push():
    """A detour fading in over a plant: the hip moves 0 -> 0.2 m sideways while the foot is
    down, and the push at the ankle with it. From its largest push the plant goes to
    0.2 m, under the hip's last frame; with ``mean`` it starts from the mean push (0.1 m)
    and stays there, since the hip reaches it on every frame, so the swing into it has
    half as far to carry."""
    from usdlattice.solve.ik import plant_offsets

    F = 11
    W_src, _ = _leg(F)
    ramp = np.linspace(0.0, 0.2, F)
    W = W_src.copy()
    W[:, 0, 3, 2] += ramp                        # the hip, carried aside by the detour
    plants = np.ones((F, 1), bool)
    push = np.zeros((F, 3, 3))
    push[:, :, 2] = ramp[:, None]               # the whole body moves with it
    largest = plant_offsets(W, W_src, push, [(0, 1, 2)], plants, 1)[:, 0]
    mean = plant_offsets(W, W_src, push, [(0, 1, 2)], plants, 1, mean=True)[:, 0]
    np.testing.assert_allclose(largest, np.tile([0.0, 0.0, 0.2], (F, 1)), atol=1e-9)
    np.testing.assert_allclose(mean, np.tile([0.0, 0.0, 0.1], (F, 1)), atol=1e-9)
    reach = np.maximum(np.linalg.norm(W_src[:, 0, 3, :3], axis=1), 0.995)
    assert np.all(np.linalg.norm(W[:, 0, 3, :3] - mean, axis=1) <= reach + 1e-6)
