"""Attitude simulator: physics against analytic laws and an independent integrator, env semantics."""

from __future__ import annotations

import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from scipy.integrate import solve_ivp

import dynamics
from dynamics import (
    PAPER_INERTIA,
    AttitudeTask,
    SpacecraftAttitudeEnv,
    SpacecraftBatch,
    body_to_inertial_matrix,
    quat_multiply,
    rigid_body_derivative,
    rk4_step,
    rk4_step_single,
)
from dynamics.spacecraft import SCALAR_PATH_MAX_ENVS

ANISOTROPIC = np.diag([500.0, 200.0, 300.0])
# A setting in which nothing terminates, so long runs test the integrator alone.
NO_LIMITS = dict(attitude_limit=10.0, rate_limit=1e6, max_torque=1e6, max_steps=10**9)


def _integrate(q, omega, inertia, dt, steps, torque=None, single=False):
    """Integrate with the project's RK4; returns arrays of q (steps+1, 4) and ω (steps+1, 3)."""
    qs, ws = [q], [omega]
    inertia_inv = np.linalg.inv(inertia)
    for i in range(steps):
        m = np.zeros(3) if torque is None else torque(i * dt)
        if single:
            s = rk4_step_single([*q, *omega], list(m), dt, inertia.tolist(), inertia_inv.tolist())
            q, omega = np.array(s[:4]), np.array(s[4:])
        else:
            qb, wb = rk4_step(q[None], omega[None], m[None], dt, inertia)
            q, omega = qb[0], wb[0]
        qs.append(q)
        ws.append(omega)
    return np.array(qs), np.array(ws)


def _momentum_and_energy(qs, ws, inertia):
    h_body = ws @ inertia.T
    h_inertial = np.einsum("nij,nj->ni", body_to_inertial_matrix(qs), h_body)
    energy = 0.5 * np.einsum("ni,ni->n", ws, h_body)
    return h_inertial, energy


def _relative_drift(h_inertial, energy):
    h_drift = np.max(np.linalg.norm(h_inertial - h_inertial[0], axis=1)) / np.linalg.norm(h_inertial[0])
    e_drift = np.max(np.abs(energy - energy[0])) / energy[0]
    return h_drift, e_drift


# --- Torque-free motion --------------------------------------------------------------------------


@pytest.mark.parametrize("inertia", [PAPER_INERTIA, ANISOTROPIC], ids=["paper", "anisotropic"])
@pytest.mark.parametrize("single", [False, True], ids=["batched", "single"])
def test_torque_free_motion_conserves_inertial_momentum_vector_and_energy(inertia, single):
    q0 = dynamics.axis_angle_quaternion([0.3, -1.0, 0.5], 0.7)
    omega0 = np.array([0.4, -0.9, 0.6])  # tumbling off every principal axis
    qs, ws = _integrate(q0, omega0, inertia, dt=0.01, steps=2000, single=single)  # 20 s
    h_drift, e_drift = _relative_drift(*_momentum_and_energy(qs, ws, inertia))
    assert h_drift < 1e-9
    assert e_drift < 1e-9
    # The motion is not trivial: the body rates really change (gyroscopic coupling at work).
    assert np.max(np.linalg.norm(ws - omega0, axis=1)) > 0.05


def _broken_gyro_step(q, omega, dt, inertia):
    """Plain RK4 with the gyroscopic sign flipped (a classic bug) for the test below."""
    inertia_inv = np.linalg.inv(inertia)

    def f(x):
        qq, w = x[:4], x[4:]
        q_dot = 0.5 * dynamics.quat_multiply(qq, np.concatenate([[0.0], w]))
        w_dot = inertia_inv @ (np.cross(w, inertia @ w))  # should be minus
        return np.concatenate([q_dot, w_dot])

    x = np.concatenate([q, omega])
    k1 = f(x)
    k2 = f(x + dt / 2 * k1)
    k3 = f(x + dt / 2 * k2)
    k4 = f(x + dt * k3)
    x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x[:4] / np.linalg.norm(x[:4]), x[4:]


def test_momentum_vector_check_catches_a_flipped_gyroscopic_term():
    # Energy cannot see this bug (ω·(ω×Jω) = 0); the inertial momentum vector must.
    q, omega = dynamics.axis_angle_quaternion([0.3, -1.0, 0.5], 0.7), np.array([0.4, -0.9, 0.6])
    qs, ws = [q], [omega]
    for _ in range(2000):
        q, omega = _broken_gyro_step(q, omega, 0.01, ANISOTROPIC)
        qs.append(q)
        ws.append(omega)
    h_drift, e_drift = _relative_drift(*_momentum_and_energy(np.array(qs), np.array(ws), ANISOTROPIC))
    assert e_drift < 1e-9
    assert h_drift > 1e-2


# --- Against an independent high-accuracy integration -------------------------------------------

SEGMENT = 0.08  # torque is piecewise constant on these intervals (a multiple of every dt tested)


def _torque_schedule(t):
    k = int(np.floor(t / SEGMENT + 1e-9))
    return 0.4 * np.array([np.sin(0.7 * k), np.cos(1.3 * k), np.sin(0.4 * k + 1.0)])


def _reference(q0, omega0, inertia, t_end):
    """scipy DOP853 at rtol = atol = 1e-12, restarted at every torque switch (exact ZOH)."""
    inertia_inv = np.linalg.inv(inertia)

    def rhs(_t, x, m):
        q, w = x[:4], x[4:]
        q_dot = 0.5 * np.array(
            [
                -q[1] * w[0] - q[2] * w[1] - q[3] * w[2],
                q[0] * w[0] + q[2] * w[2] - q[3] * w[1],
                q[0] * w[1] - q[1] * w[2] + q[3] * w[0],
                q[0] * w[2] + q[1] * w[1] - q[2] * w[0],
            ]
        )
        return np.concatenate([q_dot, inertia_inv @ (m - np.cross(w, inertia @ w))])

    x = np.concatenate([q0, omega0])
    n_segments = round(t_end / SEGMENT)
    for k in range(n_segments):
        m = _torque_schedule(k * SEGMENT + SEGMENT / 2)
        sol = solve_ivp(rhs, (0.0, SEGMENT), x, method="DOP853", rtol=1e-12, atol=1e-12, args=(m,))
        x = sol.y[:, -1]
    return x[:4] / np.linalg.norm(x[:4]), x[4:]


def _rk4_error(dt, inertia, t_end, reference):
    q0 = dynamics.axis_angle_quaternion([1.0, 2.0, -0.5], 0.9)
    omega0 = np.array([0.8, -0.5, 1.1])
    steps = round(t_end / dt)
    qs, ws = _integrate(q0, omega0, inertia, dt, steps, torque=_torque_schedule)
    q_ref, w_ref = reference
    return max(np.max(np.abs(qs[-1] - q_ref)), np.max(np.abs(ws[-1] - w_ref)))


@pytest.mark.parametrize("inertia", [PAPER_INERTIA, ANISOTROPIC / 300.0], ids=["paper", "anisotropic"])
def test_rk4_is_fourth_order_against_dop853(inertia):
    t_end = 10.08
    reference = _reference(
        dynamics.axis_angle_quaternion([1.0, 2.0, -0.5], 0.9), np.array([0.8, -0.5, 1.1]), inertia, t_end
    )
    errors = [_rk4_error(dt, inertia, t_end, reference) for dt in (0.08, 0.04, 0.02)]
    ratios = [errors[0] / errors[1], errors[1] / errors[2]]
    for ratio in ratios:
        assert 12.0 < ratio < 20.0, (errors, ratios)


def test_env_matches_dop853_reference_over_ten_seconds():
    q0 = dynamics.axis_angle_quaternion([1.0, 2.0, -0.5], 0.9)
    omega0 = np.array([0.8, -0.5, 1.1])
    t_end = 10.08
    env = SpacecraftAttitudeEnv(**NO_LIMITS)
    obs, _ = env.reset(options={"attitude": q0, "angular_velocity": omega0})
    dt = env.task.dt
    for i in range(round(t_end / dt)):
        obs, *_ = env.step(_torque_schedule(i * dt))
    q_ref, w_ref = _reference(q0, omega0, PAPER_INERTIA, t_end)
    assert np.max(np.abs(obs[:4] - q_ref)) < 1e-6
    assert np.max(np.abs(obs[4:] - w_ref)) < 1e-6


def test_constant_torque_from_rest_about_principal_axis():
    inertia = np.diag([2.0, 3.0, 4.0])
    tau, dt, steps = 0.3, 0.01, 500
    env = SpacecraftAttitudeEnv(inertia=inertia, **NO_LIMITS)
    env.reset(options={"attitude": [1.0, 0.0, 0.0, 0.0], "angular_velocity": [0.0, 0.0, 0.0]})
    for _ in range(steps):
        obs, *_ = env.step(np.array([0.0, tau, 0.0]))
    t = steps * dt
    np.testing.assert_allclose(obs[4:], [0.0, tau * t / 3.0, 0.0], atol=1e-12)
    angle = tau * t**2 / (2 * 3.0)  # rotation about the y axis
    np.testing.assert_allclose(obs[:4], [np.cos(angle / 2), 0.0, np.sin(angle / 2), 0.0], atol=1e-10)


# --- Environment semantics ------------------------------------------------------------------------


def test_default_start_is_twenty_degrees_about_the_paper_axis_at_rest():
    obs, info = SpacecraftAttitudeEnv().reset(seed=0)
    axis = np.array([1.0, -0.5, 0.2]) / np.linalg.norm([1.0, -0.5, 0.2])
    half = np.deg2rad(10.0)
    np.testing.assert_allclose(obs, [np.cos(half), *(np.sin(half) * axis), 0.0, 0.0, 0.0], atol=1e-15)
    assert obs.dtype == np.float64
    assert info["attitude_error"] == pytest.approx(np.deg2rad(20.0), abs=1e-12)


def test_saturation_clips_torque_and_cost_uses_the_applied_torque():
    env = SpacecraftAttitudeEnv()
    env.reset()
    obs, reward, *_, info = env.step(np.array([1.0, -2.0, 0.3]))
    np.testing.assert_array_equal(info["applied_torque"], [0.5, -0.5, 0.3])
    # Re-run with the clipped torque: identical next state.
    env2 = SpacecraftAttitudeEnv()
    env2.reset()
    obs2, *_ = env2.step(np.array([0.5, -0.5, 0.3]))
    np.testing.assert_array_equal(obs, obs2)
    expected = 20.0 * (1 - obs[0] ** 2) + 2.0 * np.sum(obs[4:] ** 2) + 0.1 * (0.25 + 0.25 + 0.09)
    assert info["cost"] == pytest.approx(expected, rel=1e-14)
    assert reward == -info["cost"]


def test_cost_formula_with_custom_weights_on_the_reached_state():
    env = SpacecraftAttitudeEnv(k_att=3.0, k_rate=0.7, k_torque=5.0)
    env.reset(options={"attitude": [0.9, 0.3, -0.2, 0.1], "angular_velocity": [0.2, -0.1, 0.4]})
    torque = np.array([0.1, -0.2, 0.05])
    obs, _reward, terminated, truncated, info = env.step(torque)
    q0, omega = obs[0], obs[4:]
    expected = 3.0 * (1 - q0**2) + 0.7 * omega @ omega + 5.0 * torque @ torque
    assert info["cost"] == pytest.approx(expected, rel=1e-14)
    assert info["penalty"] == 0.0 and not terminated and not truncated
    assert info["attitude_error"] == pytest.approx(2 * np.arccos(abs(q0)), abs=1e-12)


def test_q_and_minus_q_give_the_same_cost_and_error():
    q = np.array([0.6, -0.5, 0.4, 0.48])
    results = []
    for sign in (1.0, -1.0):
        env = SpacecraftAttitudeEnv()
        env.reset(options={"attitude": sign * q, "angular_velocity": [0.1, 0.2, -0.3]})
        _, _, _, _, info = env.step(np.array([0.1, 0.0, -0.1]))
        results.append((info["cost"], info["attitude_error"]))
    assert results[0][0] == pytest.approx(results[1][0], rel=1e-13)
    assert results[0][1] == pytest.approx(results[1][1], rel=1e-13)


def test_attitude_termination_adds_the_penalty():
    # Start just inside the 2.8 rad limit and spin away from identity.
    angle = 2.79
    q = dynamics.axis_angle_quaternion([0.0, 0.0, 1.0], angle)
    env = SpacecraftAttitudeEnv()
    env.reset(options={"attitude": q, "angular_velocity": [0.0, 0.0, 2.0]})
    _, reward, terminated, truncated, info = env.step(np.zeros(3))
    assert terminated and not truncated
    assert info["attitude_error"] > 2.8
    assert info["penalty"] == 300.0
    obs = env._batch.observation()[0]
    base = 20.0 * (1 - obs[0] ** 2) + 2.0 * obs[4:] @ obs[4:]
    assert info["cost"] == pytest.approx(base + 300.0, rel=1e-14)
    assert reward == -info["cost"]


def test_rate_termination():
    env = SpacecraftAttitudeEnv(terminal_penalty=42.0)
    env.reset(options={"attitude": [1.0, 0, 0, 0], "angular_velocity": [0.0, 0.0, 7.999]})
    _, _, terminated, _, info = env.step(np.array([0.0, 0.0, 0.5]))
    assert terminated and info["penalty"] == 42.0
    # Just under the limit and braking: no termination.
    env.reset(options={"attitude": [1.0, 0, 0, 0], "angular_velocity": [0.0, 0.0, 7.999]})
    _, _, terminated, _, info = env.step(np.array([0.0, 0.0, -0.5]))
    assert not terminated and info["penalty"] == 0.0


def test_truncation_at_max_steps_is_not_termination():
    env = SpacecraftAttitudeEnv(max_steps=5)
    env.reset()
    flags = [env.step(np.zeros(3))[2:4] for _ in range(5)]
    assert flags[:4] == [(False, False)] * 4
    assert flags[4] == (False, True)


@pytest.mark.parametrize(
    ("action", "message"),
    [
        (np.array([np.nan, 0.0, 0.0]), "finite"),
        (np.array([0.0, np.inf, 0.0]), "finite"),
        (np.zeros(2), "shape"),
        (np.zeros((1, 3)), "shape"),
    ],
)
def test_bad_actions_raise(action, message):
    env = SpacecraftAttitudeEnv()
    env.reset()
    before = env._batch.observation().copy()
    with pytest.raises(ValueError, match=message):
        env.step(action)
    np.testing.assert_array_equal(env._batch.observation(), before)  # nothing was integrated


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"attitude": [0.0, 0.0, 0.0, 0.0]}, "non-zero"),
        ({"attitude": [np.nan, 0.0, 0.0, 1.0]}, "finite"),
        ({"attitude": [1.0, 0.0, 0.0]}, "shape"),
        ({"angular_velocity": [0.0, 1.0]}, "shape"),
        ({"angular_velocity": [0.0, np.inf, 0.0]}, "finite"),
        ({"spin": 1.0}, "unknown"),
    ],
)
def test_bad_reset_options_raise(options, message):
    with pytest.raises(ValueError, match=message):
        SpacecraftAttitudeEnv().reset(options=options)


def test_reset_option_normalises_the_quaternion():
    obs, _ = SpacecraftAttitudeEnv().reset(options={"attitude": [2.0, 0.0, 0.0, 2.0]})
    np.testing.assert_allclose(obs[:4], [2**-0.5, 0.0, 0.0, 2**-0.5], atol=1e-15)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"inertia": np.eye(2)},
        {"inertia": -np.eye(3)},
        {"inertia": [[1, 0.5, 0], [0, 1, 0], [0, 0, 1]]},
        {"dt": 0.0},
        {"max_steps": 0},
        {"k_att": -1.0},
    ],
)
def test_bad_constructor_arguments_raise(kwargs):
    with pytest.raises(ValueError):
        SpacecraftAttitudeEnv(**kwargs)


def test_gymnasium_env_checker_passes():
    with pytest.warns(UserWarning):  # only the "unbounded angular velocity" warnings
        check_env(SpacecraftAttitudeEnv(), skip_render_check=True)


def test_registered_with_gymnasium_and_forwards_arguments():
    env = gym.make("SpacecraftAttitude-v0", dt=0.02, max_torque=0.3)
    assert env.unwrapped.task.dt == 0.02
    assert env.action_space.high.tolist() == [0.3, 0.3, 0.3]


def test_importing_dynamics_does_not_import_torch():
    code = "import sys, dynamics; dynamics.SpacecraftAttitudeEnv().reset(); print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


# --- The batched simulator -------------------------------------------------------------------------


@pytest.mark.parametrize("inertia", [PAPER_INERTIA, ANISOTROPIC], ids=["paper", "diag"])
def test_the_quadratic_form_derivative_equals_the_equations_of_motion(inertia):
    # The batched RK4 evaluates ẋ as one constant quadratic form; check it against the equations
    # written the textbook way: ½ q ⊗ [0, ω] and J⁻¹(M − ω × Jω).
    rng = np.random.default_rng(3)
    q = rng.normal(size=(9, 4))
    omega = rng.normal(scale=2.0, size=(9, 3))
    torque = rng.normal(size=(9, 3))
    fast_q_dot, fast_omega_dot = rigid_body_derivative(q, omega, torque, inertia)
    q_dot = 0.5 * quat_multiply(q, np.concatenate([np.zeros((9, 1)), omega], 1))
    omega_dot = np.linalg.solve(inertia, (torque - np.cross(omega, omega @ inertia.T)).T).T
    np.testing.assert_allclose(fast_q_dot, q_dot, rtol=0, atol=1e-13)
    np.testing.assert_allclose(fast_omega_dot, omega_dot, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("k", [2, 12], ids=["float-path", "numpy-path"])
def test_batched_simulator_equals_k_single_envs(k):
    assert (k <= SCALAR_PATH_MAX_ENVS) == (k == 2)  # the two ids really take the two paths
    rng = np.random.default_rng(7)
    task = dict(max_steps=150)
    starts_q = rng.normal(size=(k, 4))
    starts_w = rng.normal(scale=1.5, size=(k, 3))
    starts_w[0] = [0.0, 0.0, 7.9]  # this one terminates on rate quickly and is reset
    batch = SpacecraftBatch(k, AttitudeTask(**task))
    envs = [SpacecraftAttitudeEnv(**task) for _ in range(k)]
    obs_b = batch.reset(starts_q, starts_w)
    for i, env in enumerate(envs):
        obs, _ = env.reset(options={"attitude": starts_q[i], "angular_velocity": starts_w[i]})
        np.testing.assert_array_equal(obs, obs_b[i])
    events = 0
    for _ in range(400):
        actions = rng.uniform(-0.8, 0.8, size=(k, 3))
        actions[0, 2] = 0.8
        obs_b, cost_b, term_b, trunc_b, info_b = batch.step(actions)
        for i, env in enumerate(envs):
            obs, _reward, term, trunc, info = env.step(actions[i])
            np.testing.assert_allclose(obs_b[i], obs, rtol=0, atol=1e-12)
            assert cost_b[i] == pytest.approx(info["cost"], rel=1e-12, abs=1e-12)
            assert (term_b[i], trunc_b[i]) == (term, trunc)
            np.testing.assert_array_equal(info_b["applied_torque"][i], info["applied_torque"])
            if term or trunc:
                events += 1
                env.reset(options={"attitude": starts_q[i], "angular_velocity": starts_w[i]})
        done = term_b | trunc_b
        if done.any():
            batch.reset(starts_q, starts_w, mask=done)
    assert events >= k  # every row truncated at least once, row 0 also terminated


def test_batched_simulator_refuses_to_step_finished_rows():
    batch = SpacecraftBatch(2, AttitudeTask(max_steps=1))
    batch.reset()
    batch.step(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="reset"):
        batch.step(np.zeros((2, 3)))
    batch.reset(mask=np.array([True, True]))
    batch.step(np.zeros((2, 3)))


def test_a_selected_batch_continues_exactly_like_its_rows():
    batch = SpacecraftBatch(4)
    batch.reset(angular_velocity=np.array([[0.1, 0, 0], [0, 0.2, 0], [0, 0, 0.3], [0.1, 0.1, 0.1]]))
    torque = np.full((4, 3), 0.05)
    for _ in range(5):
        batch.step(torque)
    kept = batch.select([3, 1])
    obs, *_ = kept.step(torque[[3, 1]])
    full, *_ = batch.step(torque)
    np.testing.assert_allclose(obs, full[[3, 1]], rtol=0, atol=1e-13)  # (two rows step on floats)
    np.testing.assert_array_equal(kept.steps, [6, 6])
    assert not np.shares_memory(kept.q, batch.q)


def test_per_row_batches_step_each_row_to_the_bit_as_a_batch_of_one():
    rng = np.random.default_rng(3)
    k, task = 6, AttitudeTask(max_steps=50)
    q = np.array([1.0, 0, 0, 0]) + rng.normal(scale=0.2, size=(k, 4))  # well inside the attitude limit
    w = rng.normal(scale=0.3, size=(k, 3))
    per_row, numpy_path = SpacecraftBatch(k, task, per_row=True), SpacecraftBatch(k, task)
    alone = [SpacecraftBatch(1, task) for _ in range(k)]
    per_row.reset(q, w), numpy_path.reset(q, w)
    for i, env in enumerate(alone):
        env.reset(q[i], w[i])
    differs = False
    for _ in range(40):
        torque = rng.uniform(-0.5, 0.5, size=(k, 3))
        obs = per_row.step(torque)[0]
        differs |= not np.array_equal(obs, numpy_path.step(torque)[0])
        for i, env in enumerate(alone):
            np.testing.assert_array_equal(obs[i], env.step(torque[i : i + 1])[0][0])
    assert differs  # the batched numpy path does round differently: per_row is what makes them equal
    assert per_row.select([4, 1]).per_row


def test_the_env_draws_random_starts_from_its_own_generator_when_asked():
    from dynamics import attitude_error, default_start, random_starts

    env = SpacecraftAttitudeEnv(start_max_angle=np.deg2rad(60.0), start_max_rate=0.05)
    first, _ = env.reset(seed=7)
    again, _ = SpacecraftAttitudeEnv(start_max_angle=np.deg2rad(60.0), start_max_rate=0.05).reset(seed=7)
    np.testing.assert_array_equal(first, again)  # seeded: the same start
    q, omega, _ = random_starts(np.random.default_rng(7), 1, np.deg2rad(60.0), 0.05)
    np.testing.assert_allclose(first, np.concatenate([q[0], omega[0]]), rtol=1e-15, atol=1e-16)
    starts = np.array([env.reset()[0] for _ in range(200)])
    angles = np.rad2deg(attitude_error(starts[:, :4]))
    assert angles.max() <= 60.0 and angles.max() > 45.0 and len(set(angles.round(9))) == 200
    assert (np.linalg.norm(starts[:, 4:], axis=1) <= 0.05).all()
    np.testing.assert_allclose(np.linalg.norm(starts[:, :4], axis=1), 1.0, rtol=1e-15)
    # options still choose the start; without start_max_angle the paper's start stays
    chosen, _ = env.reset(options={"attitude": [1.0, 0, 0, 0], "angular_velocity": [0.0, 0, 0]})
    np.testing.assert_array_equal(chosen, [1.0, 0, 0, 0, 0, 0, 0])
    paper, _ = SpacecraftAttitudeEnv().reset(seed=7)
    np.testing.assert_allclose(paper, np.concatenate(default_start()), rtol=1e-15)
    with pytest.raises(ValueError, match="max_angle must be in"):
        SpacecraftAttitudeEnv(start_max_angle=4.0)
