"""Every task's default physics profile is stable under extreme controls, in C MuJoCo and in MJX.

C MuJoCo: 256 worlds x 1000 steps per task and control law, no resets, for the default profile of
each backend (MJX's, whose parity tests tie MJX to C with the same options; and the `c` backend's,
Gymnasium's solver options with Euler where measured) and for Gymnasium's exact options. MJX:
the same check at full size is `benchmarks/stability.py` (minutes per task on 2 cores; its table
is in docs/stability.md); here every task's compiled race world runs 1000 bang-bang steps with its falls
and resets.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest

import mjx_race
from mjx_race.env import PROFILE_NAMES, named_physics
from mjx_race import stability
from mjx_race.tasks import TASKS, PhysicsProfile

WORLDS, STEPS = 256, 1000
# Stable profiles stay well below this (the largest seen: 126, Walker2d under bang-bang); a
# diverging one passes 1e10 (MuJoCo's own instability bound).
MAX_STABLE_QVEL = 1e3


# A converged solver (the `c` default, Gymnasium's options) costs more, RK4 4x Euler: the suite
# steps an eighth of the worlds there; `benchmarks/stability.py --profile c` runs all 256.
WORLDS_OF = {"mjx": WORLDS, "c": WORLDS // 8, "gymnasium": WORLDS // 8}


# Gymnasium's exact options are checked where they differ from the `c` default (RK4 on Hopper
# and Walker2d); elsewhere they are that default.
PROFILES = [
    (t, p) for t in mjx_race.TASKS for p in PROFILE_NAMES if p != "gymnasium" or TASKS[t].gymnasium_physics != TASKS[t].c_physics
]


@pytest.mark.slow
@pytest.mark.parametrize("law", stability.LAWS)
@pytest.mark.parametrize(("task", "profile"), PROFILES)
def test_default_profile_is_stable_in_c(task, profile, law):
    """Each backend's default profile (MJX: ours; C: Gymnasium's solver, Euler where measured) and
    Gymnasium's exact options (the `sa` grid's), stepped in C."""
    task_config = dataclasses.replace(TASKS[task], physics=named_physics(TASKS[task], profile))
    result = stability.check(task_config, "c", law, WORLDS_OF[profile], STEPS)
    assert result.diverged == 0 and result.max_abs_qvel < MAX_STABLE_QVEL, result


@pytest.mark.slow
def test_the_check_catches_a_diverging_profile():
    """HalfCheetah at Newton 1 / 4, the profile that made its training go NaN."""
    cheap = dataclasses.replace(TASKS["MultiHalfCheetah"], physics=PhysicsProfile("euler", "newton", 1, 4))
    result = stability.check(cheap, "c", "bang", WORLDS, STEPS)
    assert result.diverged > 0 and result.max_abs_qvel > MAX_STABLE_QVEL, result


def test_check_names_bad_arguments():
    with pytest.raises(ValueError, match="unknown backend 'gpu'.*mjx"):
        stability.check(TASKS["MultiHopper"], "gpu", "bang")
    with pytest.raises(ValueError, match="unknown control law 'wild'.*bang"):
        stability.check(TASKS["MultiHopper"], "c", "wild")
    with pytest.raises(ValueError, match="unknown physics profile 'gym'.*gymnasium"):
        named_physics(TASKS["MultiHopper"], "gym")


def _groups():
    return [pytest.param(t, marks=pytest.mark.xdist_group(t)) for t in mjx_race.TASKS]


@pytest.mark.slow
@pytest.mark.parametrize("task", _groups())
def test_race_world_stays_finite_under_bang_bang(get_compiled, task):
    c = get_compiled(task, 3)
    env = c.env
    rng = np.random.default_rng(0)
    low, high = np.asarray(env.action_low), np.asarray(env.action_high)
    state, top, events = c.reset(jax.random.PRNGKey(0)), 0.0, 0
    for _ in range(STEPS):
        state = c.step(state, stability.controls("bang", rng, (3, env.action_size), low, high))
        qvel = np.asarray(env.physics.view(state.data).qvel)
        assert np.all(np.isfinite(qvel)) and np.all(np.isfinite(np.asarray(state.obs)))
        top, events = max(top, float(np.abs(qvel).max())), events + int(np.sum(state.nonfinite))
    assert events == 0 and top < MAX_STABLE_QVEL, (events, top)
