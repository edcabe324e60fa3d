"""Take the pops out of a result: its change from the source, low-passed where it jerks.

The deformation, the joint limits and the leg IK each change the pose frame by frame;
where their changes start or stop abruptly a joint jumps between two frames, faster than
the performer ever moved it. Here the result's change from its source is read joint by
joint as local offsets (rotation vectors and translations, :mod:`usdlattice.solve.offsets`),
and around every frame whose one-frame joint acceleration exceeds ``DEPOP_RATIO`` times
the source's largest, those offsets are replaced by their Gaussian low-pass; the window
widens (``DEPOP_SIGMAS_S``) until no such frame is left. The low-pass spreads a jump
over the frames around it (the detour starts earlier and ends later, as a performer's
would); frames farther than the widest window's reach from every pop keep their offsets
exactly.

:func:`settle` low-passes the whole change, every frame and joint, over a sample or so:
the jitter the iterations and the leg IK leave from one sample to the next.

NumPy only; row-vector world matrices (F,J,4,4).
"""
from __future__ import annotations

import numpy as np

from usdlattice import constants as K
from .offsets import apply_offsets, local_offsets
from .timing import frame_kinematics


def _accel(P, secs):
    """Largest one-frame joint acceleration per frame, ``(F,)``, 0 at the end frames
    (:func:`usdlattice.solve.timing.frame_kinematics` there takes its neighbour's)."""
    a = frame_kinematics(P, secs)[1]
    if a.size:
        a[[0, -1]] = 0.0
    return a


def _gauss(x, sig):
    """Gaussian low-pass along axis 0, edges padded with the end values; ``sig`` in frames."""
    F = x.shape[0]
    r = int(3 * sig + 0.5)
    if r < 1 or F < 3:
        return x
    taps = np.arange(-r, r + 1)
    k = np.exp(-0.5 * (taps / sig) ** 2)
    k /= k.sum()
    ext = np.concatenate([np.repeat(x[:1], r, 0), x, np.repeat(x[-1:], r, 0)])
    out = np.zeros_like(x)
    for t, wk in zip(taps, k):
        out += wk * ext[r + t:r + t + F]
    return out


def around(frames: np.ndarray, sig: float) -> np.ndarray:
    """The blend ``(F,)`` in [0,1] that takes a low-pass of width ``sig`` (frames) around
    the marked ``frames`` (F,) bool: 1 within the low-pass' own reach (2 sigma) of them,
    faded out smoothly beyond, 0 far away."""
    F = len(frames)
    r = int(np.ceil(2 * sig)) + 1
    m = np.zeros(F)
    for f in np.flatnonzero(frames):
        m[max(f - r, 0):f + r + 1] = 1.0
    return np.clip(_gauss(m, max(sig / 2, 0.5)) * 2.0, 0.0, 1.0)


def smooth_pops(W_src: np.ndarray, W: np.ndarray, secs: np.ndarray, parents: np.ndarray,
                skel_world: np.ndarray, body: np.ndarray, ratio: float = K.DEPOP_RATIO,
                sigmas=K.DEPOP_SIGMAS_S, a_floor: float = K.ACCEL_FLOOR):
    """The result with its offsets from the source low-passed around its pops.

    Parameters
    ----------
    W_src, W : (F,J,4,4) float
        Source and result world matrices (meters).
    secs : (F,) float
        Sample times, seconds.
    parents : (J,) int
    skel_world : (F,4,4) float
    body : (J,) bool
        Joints whose accelerations count (the body joints).
    ratio : float
        Largest one-frame acceleration allowed, over the source's largest.
    sigmas : sequence of float
        Low-pass widths tried in turn, seconds.
    a_floor : float
        Floor of the source's largest acceleration (m/s^2), as in the metrics.
    Returns
    -------
    W : (F,J,4,4) float
    frames : int
        Frames whose offsets were low-passed.
    """
    F = W.shape[0]
    body = np.asarray(body, bool)
    if F < 5 or not body.any():
        return W, 0
    a_ref = max(float(_accel(W_src[:, body, 3, :3], secs).max()), a_floor)
    limit = ratio * a_ref
    pops = _accel(W[:, body, 3, :3], secs) > limit
    if not pops.any():
        return W, 0
    rot, trans = local_offsets(W_src, W, parents, skel_world)
    dt = float(np.median(np.diff(secs)))
    touched = np.zeros(F, bool)
    out = W
    for s in sigmas:
        sig = s / max(dt, 1e-9)
        m = around(pops, sig)[:, None, None]
        rot = (1 - m) * rot + m * _gauss(rot, sig)
        trans = (1 - m) * trans + m * _gauss(trans, sig)
        touched |= m[:, 0, 0] > 0
        out = apply_offsets(W_src, rot, trans, parents, skel_world)
        pops = _accel(out[:, body, 3, :3], secs) > limit
        if not pops.any():
            break
    return out, int(touched.sum())


def settle(W_src: np.ndarray, W: np.ndarray, parents: np.ndarray, skel_world: np.ndarray,
           samples: float = K.SETTLE_SAMPLES) -> np.ndarray:
    """``W`` with every joint's change of local transform from ``W_src`` low-passed in time
    (a Gaussian of ``samples`` samples, truncated at 3 sigma, the ends held): the change
    loses its sample-to-sample jitter, and a joint the result left unchanged at a frame
    stays unchanged there, bit for bit.

    Parameters
    ----------
    W_src, W : (F,J,4,4) float
        Source and result world matrices (row-vector); ``W`` keeps ``W_src``'s local
        scales.
    parents : (J,) int
    skel_world : (F,4,4) float
    samples : float
        The Gaussian's sigma, in samples (0: ``W`` itself).

    Returns
    -------
    (F,J,4,4) float
    """
    if samples <= 0 or W.shape[0] < 3 or np.array_equal(W, W_src):
        return W
    rot, trans = local_offsets(W_src, W, parents, skel_world)
    # a frame and joint the result left as it was (to far below any float's precision:
    # SETTLE_EPS) keeps it, bit for bit
    moved = ((np.abs(rot).max(axis=-1) > K.SETTLE_EPS) |
             (np.abs(trans).max(axis=-1) > K.SETTLE_EPS))[..., None]
    return apply_offsets(W_src, np.where(moved, _gauss(rot, samples), 0.0),
                         np.where(moved, _gauss(trans, samples), 0.0), parents, skel_world)


__all__ = ["smooth_pops", "around", "settle"]
