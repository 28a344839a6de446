"""SE(3) helpers. A pose is a 4x4 float64 sensor-to-world matrix, z up; Euler angles are ZYX:
R = Rz(yaw) @ Ry(pitch) @ Rx(roll); a 6-vector is (x, y, z, roll, pitch, yaw)."""
from __future__ import annotations

import numpy as np


def xyzrpy_to_se3(xyzrpy) -> np.ndarray:
    """(..., 6) x, y, z, roll, pitch, yaw -> (..., 4, 4), R = Rz(yaw) Ry(pitch) Rx(roll)."""
    v = np.asarray(xyzrpy, dtype=np.float64)
    roll, pitch, yaw = v[..., 3], v[..., 4], v[..., 5]
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    T = np.zeros(v.shape[:-1] + (4, 4))
    T[..., 0, 0] = cy * cp
    T[..., 0, 1] = cy * sp * sr - sy * cr
    T[..., 0, 2] = cy * sp * cr + sy * sr
    T[..., 1, 0] = sy * cp
    T[..., 1, 1] = sy * sp * sr + cy * cr
    T[..., 1, 2] = sy * sp * cr - cy * sr
    T[..., 2, 0] = -sp
    T[..., 2, 1] = cp * sr
    T[..., 2, 2] = cp * cr
    T[..., :3, 3] = v[..., :3]
    T[..., 3, 3] = 1.0
    return T


def se3_to_xyzrpy(T) -> np.ndarray:
    """(..., 4, 4) -> (..., 6) x, y, z, roll, pitch, yaw (ZYX; pitch in [-pi/2, pi/2])."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    yaw = np.arctan2(R[..., 1, 0], R[..., 0, 0])
    pitch = np.arctan2(-R[..., 2, 0], np.hypot(R[..., 0, 0], R[..., 1, 0]))
    roll = np.arctan2(R[..., 2, 1], R[..., 2, 2])
    return np.concatenate([T[..., :3, 3], np.stack([roll, pitch, yaw], axis=-1)], axis=-1)


def invert_se3(T) -> np.ndarray:
    """Inverse of rigid transforms (..., 4, 4) without a general matrix inverse."""
    T = np.asarray(T, dtype=np.float64)
    R_t = np.swapaxes(T[..., :3, :3], -1, -2)
    out = np.zeros_like(T)
    out[..., :3, :3] = R_t
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", R_t, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def planar_pose_error(estimate, reference) -> tuple[np.ndarray, np.ndarray]:
    """Translation (m, in the plane) and heading (degrees) of inv(reference) @ estimate, per (..., 4, 4) pair."""
    delta = invert_se3(reference) @ np.asarray(estimate, dtype=np.float64)
    return (np.linalg.norm(delta[..., :2, 3], axis=-1),
            np.degrees(np.abs(np.arctan2(delta[..., 1, 0], delta[..., 0, 0]))))


def rotation_to_quaternion(R) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) unit quaternions (qx, qy, qz, qw), qw >= 0.

    Picks the numerically largest of the four candidate components per matrix (Shepperd)."""
    R = np.asarray(R, dtype=np.float64)
    shape = R.shape[:-2]
    R = R.reshape(-1, 3, 3)
    m00, m11, m22 = R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]
    trace = m00 + m11 + m22
    q = np.empty((R.shape[0], 4))
    case = np.argmax(np.stack([trace, m00, m11, m22], axis=1), axis=1)

    c = case == 0
    s = 2.0 * np.sqrt(np.maximum(1.0 + trace[c], 1e-300))
    q[c] = np.stack([(R[c, 2, 1] - R[c, 1, 2]) / s, (R[c, 0, 2] - R[c, 2, 0]) / s,
                     (R[c, 1, 0] - R[c, 0, 1]) / s, 0.25 * s], axis=1)
    c = case == 1
    s = 2.0 * np.sqrt(np.maximum(1.0 + m00[c] - m11[c] - m22[c], 1e-300))
    q[c] = np.stack([0.25 * s, (R[c, 0, 1] + R[c, 1, 0]) / s, (R[c, 0, 2] + R[c, 2, 0]) / s,
                     (R[c, 2, 1] - R[c, 1, 2]) / s], axis=1)
    c = case == 2
    s = 2.0 * np.sqrt(np.maximum(1.0 - m00[c] + m11[c] - m22[c], 1e-300))
    q[c] = np.stack([(R[c, 0, 1] + R[c, 1, 0]) / s, 0.25 * s, (R[c, 1, 2] + R[c, 2, 1]) / s,
                     (R[c, 0, 2] - R[c, 2, 0]) / s], axis=1)
    c = case == 3
    s = 2.0 * np.sqrt(np.maximum(1.0 - m00[c] - m11[c] + m22[c], 1e-300))
    q[c] = np.stack([(R[c, 0, 2] + R[c, 2, 0]) / s, (R[c, 1, 2] + R[c, 2, 1]) / s, 0.25 * s,
                     (R[c, 1, 0] - R[c, 0, 1]) / s], axis=1)

    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1.0
    return q.reshape(shape + (4,))
