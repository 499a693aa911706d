"""Gymnasium v5 reference environments set to a given state and physics profile, for parity tests."""

from __future__ import annotations

import gymnasium
import mujoco
import numpy as np

from mjx_race.physics import apply_profile
from mjx_race.tasks import PhysicsProfile, TaskConfig


def make_reference(task: TaskConfig, profile: PhysicsProfile):
    """The unwrapped Gymnasium env of `task` with `profile`'s integrator and solver settings."""
    env = gymnasium.make(task.name).unwrapped
    env.reset(seed=0)
    apply_profile(env.model, profile)
    return env


def set_state(env, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
    """Gymnasium's own reset path (mj_resetData, set_state, mj_forward); returns `_get_obs()`."""
    mujoco.mj_resetData(env.model, env.data)
    env.set_state(np.asarray(qpos, np.float64), np.asarray(qvel, np.float64))
    return env._get_obs()


def step(env, action: np.ndarray):
    """One Gymnasium step: (obs, reward, terminated, info with the reward terms)."""
    obs, reward, terminated, _, info = env.step(np.asarray(action, np.float64))
    return obs, reward, terminated, info
