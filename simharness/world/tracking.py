"""An interacting multiple model (IMM) tracker for perceived actors: is it standing, or moving, and how fast?

A walker waiting at the kerb and a walker crossing differ by ~1.4 m/s, while the camera's position noise is
0.3 m + 4 % of the range per frame (0.7 m at 10 m). A single constant-velocity filter that follows a walker's start
within a few frames (the alpha-beta filter, gains 0.5 / 0.2) reports a *standing* walker at 1.5-2.5 m/s of pure
noise: its predicted trail swings across the scooter's path and the yielding rule, and a policy trained on its
tracks, stop for people who are not going anywhere (the perceived suite's stalls). The textbook answer is the IMM
(Blom and Bar-Shalom, "The interacting multiple model algorithm for systems with Markovian switching
coefficients", IEEE TAC 1988; Bar-Shalom, Li and Kirubarajan, "Estimation with Applications to Tracking and
Navigation", 2001, ch. 11): two Kalman filters run side by side, one that says the actor stands (its velocity is
zero, its position wanders by ``STILL_WANDER`` m/s) and one that says it moves at a near-constant velocity
(white-noise acceleration ``accel_sigma``), and the probability of each follows from how well it predicted the
detections, with a Markov switch between them (``start_prob`` and ``stop_prob`` per frame). The reported state is
the probability-weighted mix.

What it buys and costs, measured on a scripted walker 6 and 12 m away with the ``camera`` detector (0.3 m + 4 %,
7 % misses; 40 seeds; the alpha-beta filter in brackets): a standing walker reports 0.16-0.21 m/s (1.7-2.4); one
crossing at 1.4 m/s reports 1.31 (1.40); the reported speed passes 0.7 m/s a median 0.9-1.0 s after it sets off,
1.1-1.3 s for nine in ten (the alpha-beta filter's noise passes it before the walker moves). The switch is
asymmetric (a standing actor is 5 times likelier to set off than a moving one to stop) because with the
symmetric 0.05 both ways a steady walker read 1.0 m/s. The start lag is the detector's: at 10 Hz and 0.7 m of
noise one second of fixes measures a velocity to ~0.8 m/s, so nothing tells a walker who set off from one who
stands any sooner.

Closed loop, that lag outweighs the noise, so the presets keep the alpha-beta filter and the IMM is a perception
file's choice (``tracker = "imm"``). The expert's held rule (``edge-run --expert --expert-sees tracks-held
--routes 20 --scenario all --traffic light``) on the 120-episode perceived suite: 82.5 % success, 7 walkers and
14 cars at fault, with the IMM; 95.8 %, 0 and 5 with the alpha-beta filter (the same commit; no episode blocked
with either). On the timed crossing walker alone, 20 routes, IMM variants with ``accel_sigma`` 3 and 4 and
``start_prob`` 0.1 hit 5 and 4. The alpha-beta filter's noise yields to every walker near the path, the one about
to step out included; it is what the stalls of a policy trained on it cost.

All tracks of a step are filtered at once as arrays (``K`` tracks × 2 models × 4 states ``x, y, vx, vy``). The
algebra is filterpy's ``IMMEstimator`` over two ``KalmanFilter`` (Joseph-form update), which the tests check it
against. filterpy runs one track per Python object: 0.17 ms a track per step on this host, where this takes
0.06 ms for 1 track, 0.08 ms for 8 and 0.16 ms for 30 (predict and update, measured once on a quiet host). One
difference: a frame without a detection only predicts, and the model probabilities become their prediction
(``mu @ M``), where filterpy keeps the last posterior.
"""
from __future__ import annotations

import numpy as np

#: A standing actor's position still wanders (weight shifts, a detector box that breathes): m/s of random walk.
STILL_WANDER = 0.05
#: The speed prior of a new track (1 sigma per axis, m/s): a walker's pace; a car's urban speed.
INIT_SPEED = {"pedestrian": 1.5, "vehicle": 6.0}
#: A new track is as likely to stand as to move.
INIT_MU = (0.5, 0.5)
STILL, MOVING = 0, 1


def model_matrices(dt: float, accel_sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """(F, Q), each (2, 4, 4): the standing model (velocity set to zero, position random walk) and the constant
    velocity model (white-noise acceleration ``accel_sigma`` m/s², discretised as filterpy's
    ``Q_discrete_white_noise``)."""
    F = np.zeros((2, 4, 4))
    F[STILL, 0, 0] = F[STILL, 1, 1] = 1.0
    F[MOVING] = np.eye(4)
    F[MOVING, 0, 2] = F[MOVING, 1, 3] = dt
    Q = np.zeros((2, 4, 4))
    Q[STILL, 0, 0] = Q[STILL, 1, 1] = STILL_WANDER ** 2 * dt
    q = accel_sigma ** 2 * np.array([[dt ** 4 / 4, dt ** 3 / 2], [dt ** 3 / 2, dt ** 2]])
    for a in (0, 1):  # per axis: (position a, velocity a)
        Q[MOVING][np.ix_((a, a + 2), (a, a + 2))] = q
    return F, Q


def switch_matrix(start_prob: float, stop_prob: float) -> np.ndarray:
    """The Markov chain between the two models per frame: a standing actor sets off with ``start_prob``, a moving
    one stops with ``stop_prob``."""
    return np.array([[1 - start_prob, start_prob], [stop_prob, 1 - stop_prob]])


def new_state(zx: float, zy: float, r: float, speed_sigma: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(x (2, 4), P (2, 4, 4), mu (2,)) of a track started on one detection with variance ``r`` per axis."""
    x = np.tile([zx, zy, 0.0, 0.0], (2, 1))
    P = np.tile(np.diag([r, r, speed_sigma ** 2, speed_sigma ** 2]), (2, 1, 1))
    return x, P, np.array(INIT_MU, float)


def predict(x: np.ndarray, P: np.ndarray, mu: np.ndarray, F: np.ndarray, Q: np.ndarray, M: np.ndarray):
    """One IMM prediction of ``K`` tracks: mix the models' states by the mixing probabilities, then predict each.
    ``x`` (K, 2, 4), ``P`` (K, 2, 4, 4), ``mu`` (K, 2); ``Q`` (2, 4, 4) or one per track (K, 2, 4, 4). Returns
    (x, P, cbar), cbar (K, 2) the predicted model probabilities."""
    cbar = mu @ M  # (K, 2)
    omega = M[None] * mu[:, :, None] / cbar[:, None, :]  # (K, from i, to j)
    x0 = np.einsum("kij,kis->kjs", omega, x)
    d = x[:, :, None, :] - x0[:, None, :, :]  # (K, i, j, 4)
    P0 = np.einsum("kij,kijs,kijt->kjst", omega, d, d) + np.einsum("kij,kist->kjst", omega, P)
    xp = np.einsum("jst,kjt->kjs", F, x0)
    Pp = np.einsum("jsa,kjab,jtb->kjst", F, P0, F) + Q
    return xp, Pp, cbar


def update(x: np.ndarray, P: np.ndarray, cbar: np.ndarray, z: np.ndarray, r: np.ndarray):
    """The IMM update of ``K`` tracks on one detection each: ``z`` (K, 2), ``r`` (K,) its variance per axis. Each
    model's Kalman update (Joseph form) and its likelihood; the model probabilities follow. Returns (x, P, mu)."""
    y = z[:, None, :] - x[:, :, :2]  # (K, 2, 2) innovation per model
    S = P[:, :, :2, :2] + r[:, None, None, None] * np.eye(2)
    det = S[..., 0, 0] * S[..., 1, 1] - S[..., 0, 1] * S[..., 1, 0]
    Si = np.stack([np.stack([S[..., 1, 1], -S[..., 0, 1]], -1), np.stack([-S[..., 1, 0], S[..., 0, 0]], -1)], -2)
    Si /= det[..., None, None]
    K = np.einsum("kmsa,kmab->kmsb", P[:, :, :, :2], Si)  # P H^T S^-1, (K, 2, 4, 2)
    xn = x + np.einsum("kmsa,kma->kms", K, y)
    IKH = np.eye(4) - np.concatenate([K, np.zeros(K.shape)], axis=-1)  # I - K H, H = [I 0]
    Pn = np.einsum("kmsa,kmab,kmtb->kmst", IKH, P, IKH) + r[:, None, None, None] * np.einsum("kmsa,kmta->kmst", K, K)
    logl = -0.5 * np.einsum("kma,kmab,kmb->km", y, Si, y) - np.log(2 * np.pi) - 0.5 * np.log(det)
    w = cbar * np.exp(logl - logl.max(axis=1, keepdims=True))
    return xn, Pn, w / w.sum(axis=1, keepdims=True)


def combine(x: np.ndarray, mu: np.ndarray) -> np.ndarray:
    """The reported state (K, 4): the models' states weighted by their probabilities."""
    return np.einsum("km,kms->ks", mu, x)
