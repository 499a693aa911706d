"""Gymnasium's reference env is made without MuJoCo's `settotalmass` deprecation (its
half_cheetah.xml sets it), MuJoCo's other warnings still reach the user, and its integrator can be
set to another one."""

from __future__ import annotations

import warnings

import gymnasium
import mujoco
import pytest

import mjx_race
from sweeps import gym_eval


def test_halfcheetah_env_is_made_without_the_totalmass_deprecation(capfd, tmp_path, monkeypatch):
    seen: list[str] = []
    mujoco.set_mju_user_warning(seen.append)
    try:
        gymnasium.make("HalfCheetah-v5").close()
    finally:
        mujoco.set_mju_user_warning(None)
    assert any(m.startswith(gym_eval.TOTALMASS_DEPRECATION) for m in seen)  # this MuJoCo warns: the test can fail
    monkeypatch.chdir(tmp_path)  # MuJoCo's default handler also appends to ./MUJOCO_LOG.TXT
    env, _ = gym_eval.gym_env(mjx_race.tasks.TASKS["MultiHalfCheetah"])
    env.close()
    printed = capfd.readouterr()
    assert gym_eval.TOTALMASS_DEPRECATION not in printed.out + printed.err
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()
    assert mujoco.get_mju_user_warning() is None  # MuJoCo's own handler is back


def test_other_mujoco_warnings_pass_through_as_python_warnings():
    with gym_eval.without_totalmass_deprecation():
        handler = mujoco.get_mju_user_warning()
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # dropped: a warning would raise here
            handler(f"{gym_eval.TOTALMASS_DEPRECATION} and will be removed")
        with pytest.warns(RuntimeWarning, match="MuJoCo: Nan, Inf or huge value"):
            handler("Nan, Inf or huge value in QACC at DOF 0.")


def test_the_integrator_is_gymnasiums_unless_set_and_a_bad_name_lists_the_allowed():
    hopper = mjx_race.tasks.TASKS["MultiHopper"]
    own, _ = gym_eval.gym_env(hopper)
    euler, _ = gym_eval.gym_env(hopper, "euler")
    assert own.unwrapped.model.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4  # Gymnasium's hopper.xml
    assert euler.unwrapped.model.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    own.close(), euler.close()
    with pytest.raises(ValueError, match=r"unknown integrator 'verlet'; allowed: \['euler', 'implicit'"):
        gym_eval.gym_env(hopper, "verlet")
