"""The PettingZoo and Gymnasium adapters, checked by those libraries' own tests, and used by
Stable-Baselines3's PPO and a random policy."""

from __future__ import annotations

import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from pettingzoo.test import parallel_api_test, parallel_seed_test

from mjx_race.adapters import RaceGymEnv, RaceParallelEnv, RaceVectorEnv

TASK, RACERS, WORLDS = "MultiHopper", 3, 4
ADAPTERS = pytest.mark.xdist_group("adapters")


@pytest.mark.slow
@ADAPTERS
def test_parallel_env_passes_pettingzoos_api_and_seed_tests():
    env = RaceParallelEnv(TASK, RACERS, backend="c")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # PettingZoo reports a missing or extra agent by a warning
        parallel_api_test(env, num_cycles=1000)
    parallel_seed_test(lambda: RaceParallelEnv(TASK, RACERS, backend="c"))


@ADAPTERS
def test_a_random_policy_races_through_the_parallel_env_until_every_racer_is_out():
    env = RaceParallelEnv(TASK, RACERS, backend="c", render_mode="rgb_array", size=(96, 128))
    obs, infos = env.reset(seed=3)
    assert sorted(obs) == env.possible_agents and all(o.dtype == np.float32 for o in obs.values())
    assert all(o.shape == env.observation_space(a).shape for a, o in obs.items())
    frame = env.render()
    assert frame.shape == (96, 128, 3) and frame.dtype == np.uint8 and frame.std() > 1.0
    ended, steps = set(), 0
    while env.agents:
        live = list(env.agents)
        obs, rewards, terms, truncs, _ = env.step({a: env.action_space(a).sample() for a in live})
        assert set(obs) == set(rewards) == set(terms) == set(truncs) == set(live)
        ended |= {a for a in live if terms[a] or truncs[a]}
        assert not ended & set(env.agents)  # an agent that ended is gone
        steps += 1
    assert ended == set(env.possible_agents) and steps <= env.race.task.episode_length
    env.close()


@pytest.mark.slow
@ADAPTERS
def test_one_racer_env_passes_gymnasiums_check_env():
    made = gymnasium.make(f"mjx_race/{TASK}-v0", backend="c", render_mode="rgb_array", size=(96, 128))
    check_env(made.unwrapped)  # from the registry: its render modes are checked too
    env = RaceGymEnv(TASK, backend="c")
    obs, _ = env.reset(seed=1)
    again, _ = env.reset(seed=1)
    np.testing.assert_array_equal(obs, again)
    assert env.observation_space.shape == (env.race.obs_size,)
    padded = RaceGymEnv(TASK, backend="c", obs_slots=RACERS)  # a 3-racer race's policy, alone
    first, _ = padded.reset(seed=1)
    assert first.shape == (env.race.proprio_size + 2 * RACERS,) and not first[env.race.proprio_size :].any()


@pytest.mark.slow
@ADAPTERS
def test_vector_env_resets_each_world_in_the_same_step():
    env = RaceVectorEnv(TASK, WORLDS, backend="c")
    obs, _ = env.reset(seed=0)
    assert obs.shape == (WORLDS, env.race.obs_size) and obs.dtype == np.float32
    np.testing.assert_array_equal(obs, env.reset(seed=0)[0])
    pushes = np.tile(env.single_action_space.high, (WORLDS, 1))  # bang-bang: the hopper falls soon
    for _ in range(env.race.task.episode_length):
        obs, rewards, terms, truncs, infos = env.step(pushes)
        assert rewards.shape == terms.shape == truncs.shape == (WORLDS,)
        if infos:
            break
    ended = infos["_final_obs"]
    assert ended.any() and np.array_equal(ended, terms | truncs)
    assert not np.array_equal(infos["final_obs"][ended], obs[ended])  # the next episode's start


@pytest.mark.slow
@ADAPTERS
def test_stable_baselines3_ppo_trains_on_the_gymnasium_adapter():
    from stable_baselines3 import PPO
    from stable_baselines3.common.logger import Logger

    env = RaceGymEnv(TASK, backend="c")
    model = PPO("MlpPolicy", env, n_steps=512, batch_size=64, n_epochs=2, seed=0, device="cpu")
    model.set_logger(Logger(None, []))  # SB3's default logger makes a folder under /tmp per run
    model.learn(total_timesteps=2048)
    obs, _ = env.reset(seed=0)
    action, _ = model.predict(obs, deterministic=True)
    assert env.action_space.contains(action.astype(np.float32))
    assert model.num_timesteps >= 2048
