"""How long a ramp must be to carry a displacement at the performer's own pace.

A smoothstep ramp of amplitude ``D`` over ``T`` seconds has its largest speed
``1.5 D / T`` and its largest acceleration ``6 D / T**2``. The default method's fades
(:func:`usdlattice.methods.default.temporal_weights`) are made long enough that what
they add stays within a share (``constants.RAMP_SPEED_FRAC``, ``RAMP_ACCEL_FRAC``) of the
source's own fastest joint and largest joint acceleration. NumPy only.
"""
from __future__ import annotations

import numpy as np

from usdlattice import constants as K


def smoothstep(x, amplitude=1.0):
    """The smoothstep ``3 x^2 - 2 x^3`` of ``x`` clipped to [0, 1], times ``amplitude``:
    the shape of every fade and blend the method makes (zero slope at both ends).

    Parameters
    ----------
    x : float or (...,) float
    amplitude : float or (...,) float
        What the ramp carries; multiplied in first, as ``amplitude * x * x * (3 - 2 x)``.

    Returns
    -------
    float or (...,) float
        From 0 to ``amplitude``.
    """
    x = np.clip(x, 0.0, 1.0)
    return amplitude * x * x * (3 - 2 * x)


def joint_kinematics(P: np.ndarray, secs: np.ndarray) -> tuple:
    """One-frame speed and acceleration of every joint (finite differences on uneven
    samples): the one computation behind the method's and the report's pace measures.

    Parameters
    ----------
    P : (F,J,3) float
        Joint positions (m).
    secs : (F,) float

    Returns
    -------
    speed : (F-1,J) float
        m/s between consecutive frames.
    accel : (F-2,J) float
        m/s^2 at frames 1..F-2 (empty with fewer than 3 frames).
    """
    h = np.maximum(np.diff(secs), 1e-9)
    v = np.diff(P, axis=0) / h[:, None, None]
    a = 2 * (v[1:] - v[:-1]) / (h[1:] + h[:-1])[:, None, None]
    return np.linalg.norm(v, axis=-1), np.linalg.norm(a, axis=-1)


def peak_kinematics(P: np.ndarray, secs: np.ndarray) -> tuple:
    """Largest one-frame joint speed and acceleration of a motion.

    Parameters
    ----------
    P : (F,J,3) float
        Joint positions (m).
    secs : (F,) float
        Sample times, seconds.

    Returns
    -------
    speed : float
        m/s (0 with fewer than 2 frames).
    accel : float
        m/s^2 (0 with fewer than 3 frames).
    """
    if P.shape[0] < 2:
        return 0.0, 0.0
    v, a = joint_kinematics(P, secs)
    speed = float(v.max()) if v.size else 0.0
    if P.shape[0] < 3:
        return speed, 0.0
    return speed, float(a.max()) if a.size else 0.0


def frame_kinematics(P: np.ndarray, secs: np.ndarray) -> tuple:
    """Per frame, the fastest joint's speed and the largest joint acceleration.

    Parameters
    ----------
    P : (F,J,3) float
        Joint positions (m).
    secs : (F,) float

    Returns
    -------
    speed : (F,) float
        m/s: the larger of the one-frame speeds into and out of each frame.
    accel : (F,) float
        m/s^2 (the end frames take their neighbour's).
    """
    F = P.shape[0]
    speed, accel = np.zeros(F), np.zeros(F)
    if F < 2:
        return speed, accel
    v, a = joint_kinematics(P, secs)
    vm = v.max(axis=1)                                            # (F-1,)
    speed[:-1] = vm
    speed[1:] = np.maximum(speed[1:], vm)
    if F >= 3:
        am = a.max(axis=1)                                        # (F-2,) at frames 1..F-2
        accel[1:-1] = am
        accel[0], accel[-1] = am[0], am[-1]
    return speed, accel


def frame_runs(mask) -> list:
    """The runs of consecutive True frames of ``mask`` ``(F,) bool``, in time order, each
    as its frame indices ``(n,) int`` (a contact, a plant, a window)."""
    idx = np.flatnonzero(mask)
    if idx.size == 0:
        return []
    starts = idx[np.r_[True, np.diff(idx) > 1]]
    ends = idx[np.r_[np.diff(idx) > 1, True]]
    return [np.arange(s, e + 1) for s, e in zip(starts, ends)]


def ramp_seconds(displacement: float, speed: float, accel: float, fracs=None) -> float:
    """Shortest smoothstep ramp (s) that carries ``displacement`` (m) adding no more than
    ``RAMP_SPEED_FRAC * speed`` (m/s) and ``RAMP_ACCEL_FRAC * accel`` (m/s^2).

    Parameters
    ----------
    displacement : float
        m (0 or less: 0).
    speed, accel : float
        The source's fastest joint (m/s) and largest acceleration (m/s^2); a
        non-positive one sets no bound.
    fracs : (2,) float, optional
        The shares of ``speed`` and ``accel`` instead of ``RAMP_SPEED_FRAC`` and
        ``RAMP_ACCEL_FRAC``.
    """
    fs, fa = (K.RAMP_SPEED_FRAC, K.RAMP_ACCEL_FRAC) if fracs is None else fracs
    d = max(float(displacement), 0.0)
    t = 0.0
    if d > 0 and speed > 0:
        t = max(t, 1.5 * d / (fs * speed))
    if d > 0 and accel > 0:
        t = max(t, float(np.sqrt(6.0 * d / (fa * accel))))
    return t


def fade_pace(brisk: bool = False, brisker: bool = False):
    """The pace of a fade: the shares of the performer's fastest speed and largest
    acceleration it may add (``fracs`` of :func:`ramp_seconds`; ``None``: ``RAMP_SPEED_FRAC``
    and ``RAMP_ACCEL_FRAC``) and a detour's or a dodge's shortest fade (s,
    ``DETOUR_MIN_S``); ``brisk``: as fast as the bounds allow (``BRISK_SPEED_FRAC``,
    ``BRISK_ACCEL_FRAC``, ``BRISK_DETOUR_MIN_S``); ``brisker`` with it: the acceleration's
    share ``BRISKER_ACCEL_FRAC`` instead (the last try of the default method's ``BRISKER``)."""
    if brisk:
        return (K.BRISK_SPEED_FRAC, K.BRISKER_ACCEL_FRAC if brisker else K.BRISK_ACCEL_FRAC), \
            K.BRISK_DETOUR_MIN_S
    return None, K.DETOUR_MIN_S


def fade_seconds(displacement: float, speed: float, accel: float, shortest: float = 0.0,
                 longest: float = K.RAMP_MAX_S, fracs=None) -> float:
    """How long a fade lasts that carries ``displacement`` (m) at the performer's pace:
    :func:`ramp_seconds`, at least ``shortest`` and at most ``longest`` (s). The one rule of
    the detour's and the dodge's fades, the plants' blends and the guard's take-backs.

    Parameters
    ----------
    displacement : float
        m.
    speed, accel : float
        The source's fastest joint (m/s) and largest acceleration (m/s^2).
    shortest, longest : float
        s.
    fracs : (2,) float, optional
        As :func:`ramp_seconds`.
    """
    return min(max(ramp_seconds(displacement, speed, accel, fracs), shortest), longest)


__all__ = ["joint_kinematics", "peak_kinematics", "frame_kinematics", "frame_runs", "ramp_seconds",
           "fade_pace", "fade_seconds", "smoothstep"]
