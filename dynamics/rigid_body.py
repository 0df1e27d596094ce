"""Rigid-body attitude core: scalar-first quaternions and one RK4 step.

Conventions (the paper's Section 3.1):

* ``q = [q0, q1, q2, q3]`` is a unit quaternion, scalar first, Hamilton product, giving the
  attitude of the body frame B relative to the inertial frame N.
* ``omega`` is the body angular velocity expressed in B (rad/s).
* Kinematics ``q_dot = 0.5 * q ⊗ [0, omega]``; dynamics ``J omega_dot = M - omega × (J omega)``.

Every function works on batches: the leading axis indexes independent spacecraft, so ``q`` has
shape ``(K, 4)``, ``omega`` and ``torque`` ``(K, 3)``. A single spacecraft is ``K = 1``.
numpy only: this module must never import torch.
"""

from __future__ import annotations

import functools

import numpy as np

__all__ = [
    "attitude_error",
    "axis_angle_quaternion",
    "body_to_inertial_matrix",
    "quat_conjugate",
    "quat_multiply",
    "quat_normalize",
    "rigid_body_derivative",
    "rk4_step",
    "rk4_step_single",
]


def quat_multiply(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product ``p ⊗ q`` of scalar-first quaternions, broadcasting over leading axes."""
    p0, pv = p[..., :1], p[..., 1:]
    q0, qv = q[..., :1], q[..., 1:]
    scalar = p0 * q0 - np.sum(pv * qv, axis=-1, keepdims=True)
    vector = p0 * qv + q0 * pv + np.cross(pv, qv)
    return np.concatenate([scalar, vector], axis=-1)


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    """Conjugate ``[q0, -q1, -q2, -q3]`` (the inverse of a unit quaternion)."""
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_normalize(q: np.ndarray) -> np.ndarray:
    """Scale quaternions to unit norm along the last axis."""
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def axis_angle_quaternion(axis: np.ndarray, angle: float) -> np.ndarray:
    """Unit quaternion of a rotation by ``angle`` (rad) about ``axis`` (any non-zero length)."""
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    return np.concatenate([[np.cos(angle / 2.0)], np.sin(angle / 2.0) * axis])


def body_to_inertial_matrix(q: np.ndarray) -> np.ndarray:
    """Direction-cosine matrix C(q) with ``v_N = C(q) v_B`` (shape ``(..., 3, 3)``).

    Its transpose maps inertial components into the body frame. The inertial angular momentum
    ``H_N = C(q) J omega`` is constant in torque-free motion.
    """
    q0, q1, q2, q3 = (q[..., i] for i in range(4))
    rows = [
        [1 - 2 * (q2 * q2 + q3 * q3), 2 * (q1 * q2 - q0 * q3), 2 * (q1 * q3 + q0 * q2)],
        [2 * (q1 * q2 + q0 * q3), 1 - 2 * (q1 * q1 + q3 * q3), 2 * (q2 * q3 - q0 * q1)],
        [2 * (q1 * q3 - q0 * q2), 2 * (q2 * q3 + q0 * q1), 1 - 2 * (q1 * q1 + q2 * q2)],
    ]
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def attitude_error(q: np.ndarray) -> np.ndarray:
    """Rotation angle to the identity attitude, ``2 acos|q0|`` in ``[0, pi]`` (rad).

    Evaluated as ``2 atan2(|q_v|, |q0|)``, which is the same angle but well conditioned near 0.
    Identical for ``q`` and ``-q``.
    """
    vector_norm = np.sqrt(np.vecdot(q[..., 1:], q[..., 1:]))  # vecdot: a fraction of np.sum's call overhead
    return 2.0 * np.arctan2(vector_norm, np.abs(q[..., 0]))


@functools.lru_cache(maxsize=16)
def _quadratic_dynamics(inertia_bytes: bytes) -> tuple[np.ndarray, np.ndarray]:
    """``(Q (49, 7), T (3, 7))`` with ẋ = vec(x xᵀ) Q + M T for stacked states x = [q, ω].

    Kinematics ½ q ⊗ [0, ω] is bilinear in (q, ω) and ω̇ = J⁻¹(M − ω × Jω) is quadratic in ω
    plus linear in M, so the whole derivative is one constant quadratic form: three numpy calls
    per evaluation whatever K is, instead of a few dozen column operations.
    """
    inertia = np.frombuffer(inertia_bytes, dtype=np.float64).reshape(3, 3)
    inertia_inv = np.linalg.inv(inertia)
    form = np.zeros((7, 7, 7))  # form[i, j, k]: coefficient of x_j x_k in ẋ_i
    w = 4  # ω starts at index 4
    for i, terms in enumerate(
        [  # q ⊗ [0, ω] / 2: (sign, q index, ω component) per term
            [(-1, 1, 0), (-1, 2, 1), (-1, 3, 2)],
            [(1, 0, 0), (1, 2, 2), (-1, 3, 1)],
            [(1, 0, 1), (1, 3, 0), (-1, 1, 2)],
            [(1, 0, 2), (1, 1, 1), (-1, 2, 0)],
        ]
    ):
        for sign, qi, wi in terms:
            form[i, qi, w + wi] = 0.5 * sign
    levi = np.zeros((3, 3, 3))
    levi[0, 1, 2] = levi[1, 2, 0] = levi[2, 0, 1] = 1.0
    levi[0, 2, 1] = levi[2, 1, 0] = levi[1, 0, 2] = -1.0
    gyro = np.einsum("ijk,kl->ijl", levi, inertia)  # (ω × Jω)_i = Σ gyro[i, j, l] ω_j ω_l
    form[w:, w:, w:] = -np.einsum("mi,ijl->mjl", inertia_inv, gyro)
    torque_map = np.zeros((3, 7))
    torque_map[:, w:] = inertia_inv.T
    return form.reshape(7, 49).T.copy(), torque_map


def _state_derivative(x: np.ndarray, torque_term: np.ndarray, form: np.ndarray) -> np.ndarray:
    """ẋ of stacked states ``x = [q, ω]`` (K, 7) with the torque's part ``torque_term`` (K, 7)."""
    return (x[:, :, None] * x[:, None, :]).reshape(len(x), 49) @ form + torque_term


def _dynamics_of(inertia: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return _quadratic_dynamics(np.ascontiguousarray(inertia, dtype=np.float64).tobytes())


def rigid_body_derivative(
    q: np.ndarray, omega: np.ndarray, torque: np.ndarray, inertia: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Time derivatives ``(q_dot, omega_dot)`` for batches ``q (K,4)``, ``omega, torque (K,3)``
    (the quadratic form the RK4 step uses)."""
    form, torque_map = _dynamics_of(inertia)
    x_dot = _state_derivative(np.concatenate([q, omega], axis=1), torque @ torque_map, form)
    return x_dot[:, :4], x_dot[:, 4:]


def rk4_step(
    q: np.ndarray,
    omega: np.ndarray,
    torque: np.ndarray,
    dt: float,
    inertia: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Advance batches ``(q, omega)`` by ``dt`` with classical RK4, torque held constant (zero-order
    hold). The quaternion is renormalised after the step. Inputs are not modified. The equations of
    motion are built (and cached) once per inertia matrix, inverse included.
    """
    form, torque_map = _dynamics_of(inertia)
    x = np.concatenate([q, omega], axis=1)
    torque_term = torque @ torque_map  # constant over the step (zero-order hold)
    k1 = _state_derivative(x, torque_term, form)
    k2 = _state_derivative(x + (0.5 * dt) * k1, torque_term, form)
    k3 = _state_derivative(x + (0.5 * dt) * k2, torque_term, form)
    k4 = _state_derivative(x + dt * k3, torque_term, form)
    x_next = x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return quat_normalize(x_next[:, :4]), x_next[:, 4:]


def rk4_step_single(
    state: list[float],
    torque: list[float],
    dt: float,
    inertia: list[list[float]],
    inertia_inv: list[list[float]],
) -> list[float]:
    """The same RK4 step for ONE spacecraft, on Python floats: ``state = [q0..q3, ω1..ω3]``.

    For K = 1 numpy's per-call overhead makes :func:`rk4_step` ~10x slower than plain float
    arithmetic; training a single agent runs this path. Tests hold the two to 1e-12 of each other.
    """
    (j11, j12, j13), (j21, j22, j23), (j31, j32, j33) = inertia
    (i11, i12, i13), (i21, i22, i23), (i31, i32, i33) = inertia_inv
    m1, m2, m3 = torque

    def derivative(q0, q1, q2, q3, w1, w2, w3):
        h1 = j11 * w1 + j12 * w2 + j13 * w3
        h2 = j21 * w1 + j22 * w2 + j23 * w3
        h3 = j31 * w1 + j32 * w2 + j33 * w3
        a1 = m1 - (w2 * h3 - w3 * h2)
        a2 = m2 - (w3 * h1 - w1 * h3)
        a3 = m3 - (w1 * h2 - w2 * h1)
        return (
            -0.5 * (q1 * w1 + q2 * w2 + q3 * w3),
            0.5 * (q0 * w1 + q2 * w3 - q3 * w2),
            0.5 * (q0 * w2 + q3 * w1 - q1 * w3),
            0.5 * (q0 * w3 + q1 * w2 - q2 * w1),
            i11 * a1 + i12 * a2 + i13 * a3,
            i21 * a1 + i22 * a2 + i23 * a3,
            i31 * a1 + i32 * a2 + i33 * a3,
        )

    half = 0.5 * dt
    k1 = derivative(*state)
    k2 = derivative(*[x + half * k for x, k in zip(state, k1)])
    k3 = derivative(*[x + half * k for x, k in zip(state, k2)])
    k4 = derivative(*[x + dt * k for x, k in zip(state, k3)])
    sixth = dt / 6.0
    nxt = [x + sixth * (a + 2.0 * b + 2.0 * c + d) for x, a, b, c, d in zip(state, k1, k2, k3, k4)]
    norm = (nxt[0] ** 2 + nxt[1] ** 2 + nxt[2] ** 2 + nxt[3] ** 2) ** 0.5
    return [nxt[0] / norm, nxt[1] / norm, nxt[2] / norm, nxt[3] / norm, nxt[4], nxt[5], nxt[6]]
