"""The drop-in single-robot envs (`mjx_race/Hopper-v0`, ...): Gymnasium v5's spaces exactly, its
start for a seed, its episode under its physics options, and an SB3 policy moved between the two
without a wrapper or padding (issue 38)."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
from conftest import F32_ATOL, F32_RTOL
from gymnasium.utils.env_checker import check_env

import mjx_race
from mjx_race.adapters import ROBOT_IDS, ROBOTS, SingleRobotEnv

DROPIN = pytest.mark.xdist_group("dropin")
# Under Gymnasium's integrator and solver options, the `c` backend is C MuJoCo with float32
# observations: a step's obs and reward agree to float32 rounding (measured: < 4e-7 over a whole
# Hopper episode), so 1e-5 of the observation's scale leaves room without hiding a wrong term
# (a wrong integrator or a missing clip differs by 1e-3 or more after one step).
EPISODE_TOL = 1e-5


def _made(robot: str, **kwargs):
    """(ours, Gymnasium's): `gymnasium.make` of `mjx_race/<robot>-v0` on the c backend and of `<robot>-v5`."""
    return gymnasium.make(f"mjx_race/{robot}-v0", backend="c", **kwargs), gymnasium.make(f"{robot}-v5")


@DROPIN
@pytest.mark.parametrize("robot", list(ROBOTS))
def test_spaces_and_seeded_start_are_gymnasium_v5s(robot):
    ours, theirs = _made(robot)
    assert f"mjx_race/{robot}-v0" in ROBOT_IDS
    for space in ("observation_space", "action_space"):  # Box ==: shape, dtype, low and high
        assert getattr(ours, space) == getattr(theirs, space), space
    assert ours.observation_space.dtype == np.float64 and ours.action_space.dtype == np.float32
    for seed in (0, 7):
        obs, _ = ours.reset(seed=seed)
        ref, _ = theirs.reset(seed=seed)
        assert obs.shape == ref.shape and obs.dtype == ref.dtype
        # A reset is kinematics only (no integration step), so the physics options do not enter:
        # float32 rounding of Gymnasium's float64 values (measured < 3e-7, Humanoid's cinert and
        # cvel). A start drawn from the env's own key instead differs by the noise (measured 8e-3 to 0.4).
        np.testing.assert_allclose(obs, ref, rtol=F32_RTOL, atol=F32_ATOL)


@pytest.mark.slow
@DROPIN
def test_hopper_passes_check_env_and_names_the_allowed_robots():
    made = gymnasium.make("mjx_race/Hopper-v0", backend="c", render_mode="rgb_array", size=(96, 128))
    check_env(made.unwrapped)  # from the registry: its render mode is checked too
    with pytest.raises(ValueError, match=r"allowed: \['Ant', 'HalfCheetah', 'Hopper'"):
        SingleRobotEnv("MultiHopper")
    with pytest.raises(ValueError, match="obs_slots"):
        SingleRobotEnv("Hopper", backend="c", obs_slots=3)


@pytest.mark.slow
@DROPIN
def test_an_episode_is_gymnasiums_under_its_physics_options():
    ours, theirs = _made("Hopper", **mjx_race.gymnasium_options("MultiHopper"))
    obs, _ = ours.reset(seed=3)
    ref, _ = theirs.reset(seed=3)
    actions = np.random.default_rng(0).uniform(-1, 1, (1000, 3)).astype(np.float32)
    for t, action in enumerate(actions):
        obs, reward, terminated, truncated, _ = ours.step(action)
        ref, reward_ref, terminated_ref, truncated_ref, _ = theirs.step(action)
        scale = max(1.0, float(np.abs(ref).max()))
        np.testing.assert_allclose(obs, ref, atol=EPISODE_TOL * scale, err_msg=f"step {t}")
        np.testing.assert_allclose(reward, reward_ref, atol=EPISODE_TOL, err_msg=f"step {t}")
        assert (terminated, truncated) == (terminated_ref, truncated_ref), f"step {t}"
        if terminated or truncated:
            break
    assert t > 5  # the comparison covered steps in contact, not only the first


def _episode(model, env, seed: int) -> tuple[float, int]:
    """(return, length) of one deterministic episode of an SB3 `model` on a raw Gymnasium `env`."""
    obs, _ = env.reset(seed=seed)
    total, length, done = 0.0, 0, False
    while not done:
        action, _ = model.predict(obs, deterministic=True)
        obs, reward, terminated, truncated, _ = env.step(action)
        assert env.observation_space.contains(obs)
        total, length, done = total + reward, length + 1, terminated or truncated
    return total, length


def _ppo(env, steps: int):
    """SB3's PPO on `env`, trained `steps` (tiny: the test is about spaces, not learning)."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.logger import Logger

    model = PPO("MlpPolicy", env, n_steps=512, batch_size=64, n_epochs=1, seed=0, device="cpu")
    model.set_logger(Logger(None, []))  # SB3's default logger makes a folder under /tmp per run
    return model.learn(total_timesteps=steps)


@pytest.mark.slow
@DROPIN
def test_an_sb3_policy_moves_between_hopper_v5_and_the_dropin_env_unchanged():
    ours, theirs = _made("Hopper")
    ours_gym, _ = _made("Hopper", **mjx_race.gymnasium_options("MultiHopper"))
    trained_here = _ppo(ours, 1024)
    trained_there = _ppo(theirs, 512)
    for model in (trained_here, trained_there):
        for env in (ours, theirs):
            model.set_env(env)  # SB3 checks the spaces: it refuses any difference
            total, length = _episode(model, env, seed=1)
            assert length >= 1 and np.isfinite(total)
        # Same seed, same start, same physics options: the moved policy's episode is Gymnasium's.
        here, there = _episode(model, ours_gym, seed=2), _episode(model, theirs, seed=2)
        assert here[1] == there[1]
        np.testing.assert_allclose(here[0], there[0], rtol=EPISODE_TOL)  # measured: 2e-8, 84 and 105 steps
    # The race adapter's (13,) observation, its two zero slots, is what this env removes.
    race = gymnasium.make("mjx_race/MultiHopper-v0", backend="c")
    assert race.observation_space.shape == (13,)
    with pytest.raises(ValueError, match="[Oo]bservation spaces do not match"):
        trained_there.set_env(race)
