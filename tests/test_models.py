"""The race models are built without MuJoCo's deprecated compiler `settotalmass` and equal the
models the asset compiles to with it: every array, and a trajectory of MuJoCo's C physics."""

from __future__ import annotations

import warnings

import mujoco
import numpy as np
import pytest

from mjx_race import physics, tasks
from mjx_race.cphysics import c_model

STEPS = 100
TOTAL_MASS_TASKS = ("MultiHalfCheetah",)  # Gymnasium's assets that set a total mass


def _arrays(model: mujoco.MjModel) -> dict[str, np.ndarray]:
    return {f: getattr(model, f) for f in dir(model) if not f.startswith("_") and isinstance(getattr(model, f), np.ndarray)}


def _as_the_asset_compiles(task: tasks.TaskConfig) -> mujoco.MjModel:
    with warnings.catch_warnings():  # the deprecation warning the project no longer triggers
        warnings.simplefilter("ignore")
        return physics.apply_profile(mujoco.MjModel.from_xml_path(task.xml_path), task.physics)


def _trajectory(model: mujoco.MjModel) -> np.ndarray:
    data, rng = mujoco.MjData(model), np.random.default_rng(0)
    out = []
    for _ in range(STEPS):
        data.ctrl[:] = rng.uniform(-1, 1, model.nu)
        mujoco.mj_step(model, data)
        out.append(np.concatenate([data.qpos, data.qvel]))
    return np.stack(out)


@pytest.mark.parametrize("name", sorted(tasks.TASKS))
def test_each_model_equals_the_assets_own_compile(name):
    task = tasks.TASKS[name]
    ours, theirs = _arrays(physics.single_model(task)), _arrays(_as_the_asset_compiles(task))
    assert ours.keys() == theirs.keys()
    for field in ours:
        np.testing.assert_array_equal(ours[field], theirs[field], err_msg=field)
    # C MuJoCo on equal models: the same trajectory, bit for bit
    np.testing.assert_array_equal(_trajectory(physics.single_model(task)), _trajectory(_as_the_asset_compiles(task)))


def test_halfcheetah_weighs_its_total_mass_alone_and_in_every_lane():
    task = tasks.TASKS[TOTAL_MASS_TASKS[0]]
    spec, total = physics.load_spec(task.xml_path)
    assert total == 14.0 and spec.compiler.settotalmass == physics.NO_TOTAL_MASS
    single = physics.single_model(task)
    assert np.isclose(single.body_mass.sum(), total)
    shared = physics.shared_model(task, 3)
    assert np.isclose(shared.body_mass.sum(), 3 * total)
    np.testing.assert_array_equal(c_model(task, True).body_mass, single.body_mass)


def test_no_model_build_warns():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for name in TOTAL_MASS_TASKS:
            task = tasks.TASKS[name]
            physics.single_model(task), physics.shared_model(task, 2), c_model(task, True)
