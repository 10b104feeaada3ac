"""Plain-numpy UR5e kinematics from the public DH parameters (flange frame, no tool offset).

Only the mock's pure kinematic backend uses this, so protocol tests need neither MuJoCo nor
pinocchio; the app uses `sgdapp.drivers.kinematics` (pinocchio, matched to the sim model).
"""

from __future__ import annotations

import numpy as np
from sgdapp.drivers.interfaces import UnreachableTargetError
from sgdapp.drivers.transforms import matrix_to_rotvec

# UR5e DH parameters (Universal Robots, public); the MuJoCo model is built from these too.
D = (0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996)
A = (0.0, -0.425, -0.3922, 0.0, 0.0, 0.0)
ALPHA = (np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0)
Q_LIMIT = 2 * np.pi


def _dh(a: float, alpha: float, d: float, theta: float) -> np.ndarray:
    ct, st, ca, sa = np.cos(theta), np.sin(theta), np.cos(alpha), np.sin(alpha)
    return np.array([[ct, -st * ca, st * sa, a * ct],
                     [st, ct * ca, -ct * sa, a * st],
                     [0.0, sa, ca, d],
                     [0.0, 0.0, 0.0, 1.0]])


def fk(q: np.ndarray) -> np.ndarray:
    """Flange pose (4x4) in the base frame."""
    T = np.eye(4)
    for i in range(6):
        T = T @ _dh(A[i], ALPHA[i], D[i], float(q[i]))
    return T


def _error(T: np.ndarray, target: np.ndarray) -> np.ndarray:
    dp = target[:3, 3] - T[:3, 3]
    dr = matrix_to_rotvec(target[:3, :3] @ T[:3, :3].T)
    return np.concatenate([dp, dr])


def ik(target: np.ndarray, q_seed: np.ndarray, tol: float = 1e-6, iters: int = 40) -> np.ndarray:
    """Damped least squares from `q_seed` (the nearest solution, as the controller's qnear).

    Gives up early when the error stops shrinking, so an unreachable pose costs little time.
    """
    q = np.asarray(q_seed, dtype=np.float64).copy()
    eps = 1e-6
    best = np.inf
    stuck = 0
    for _ in range(iters):
        T = fk(q)
        err = _error(T, target)
        norm_err = float(np.linalg.norm(err))
        if norm_err > 0.999 * best:
            stuck += 1
            if stuck >= 3:
                break
        else:
            stuck = 0
        best = min(best, norm_err)
        if np.linalg.norm(err[:3]) < tol and np.linalg.norm(err[3:]) < 10 * tol:
            if np.any(np.abs(q) > Q_LIMIT):
                break
            return q
        J = np.empty((6, 6))
        for j in range(6):
            dq = q.copy()
            dq[j] += eps
            J[:, j] = _error(T, fk(dq)) / eps
        lam = 1e-4
        step = J.T @ np.linalg.solve(J @ J.T + lam * np.eye(6), err)
        norm = np.linalg.norm(step)
        if norm > 0.5:
            step *= 0.5 / norm
        q += step
    raise UnreachableTargetError("no IK solution near the seed for the requested TCP pose")
