"""Spacecraft attitude simulator of the paper (numpy only; importing it never imports torch).

Importing the package registers ``SpacecraftAttitude-v0`` and the linear-quadratic check environment
``LinearQuadratic-v0`` (:mod:`dynamics.linear`) with Gymnasium.
"""

import gymnasium as gym

from dynamics.rigid_body import (
    attitude_error,
    axis_angle_quaternion,
    body_to_inertial_matrix,
    quat_conjugate,
    quat_multiply,
    quat_normalize,
    rigid_body_derivative,
    rk4_step,
    rk4_step_single,
)
from dynamics.spacecraft import (
    ACTION_DIM,
    PAPER_INERTIA,
    STATE_DIM,
    AttitudeTask,
    SpacecraftAttitudeEnv,
    SpacecraftBatch,
    attitude_cost,
    default_start,
    random_starts,
)

ENV_ID = "SpacecraftAttitude-v0"
#: The linear-quadratic check environment (:mod:`dynamics.linear`).
LQ_ENV_ID = "LinearQuadratic-v0"

if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="dynamics.spacecraft:SpacecraftAttitudeEnv")
if LQ_ENV_ID not in gym.registry:
    gym.register(id=LQ_ENV_ID, entry_point="dynamics.linear:LinearQuadraticEnv")

__all__ = [
    "ACTION_DIM",
    "ENV_ID",
    "LQ_ENV_ID",
    "PAPER_INERTIA",
    "STATE_DIM",
    "AttitudeTask",
    "SpacecraftAttitudeEnv",
    "SpacecraftBatch",
    "attitude_cost",
    "attitude_error",
    "axis_angle_quaternion",
    "body_to_inertial_matrix",
    "default_start",
    "quat_conjugate",
    "quat_multiply",
    "quat_normalize",
    "random_starts",
    "rigid_body_derivative",
    "rk4_step",
    "rk4_step_single",
]
