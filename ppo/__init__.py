"""Pure-JAX PPO with GAE, fused with `mjx_race` rollouts (see README.md)."""

from ppo.config import PPOConfig
from ppo.evaluate import evaluate
from ppo.gae import gae
from ppo.loop import DeviceGroups, SeedPrograms, fit, fit_seeds, seed_keys, seed_programs
from ppo.policy import Policy, load_policy
from ppo.train import Trainer, TrainState, make_train

__all__ = [
    "DeviceGroups",
    "PPOConfig",
    "Policy",
    "SeedPrograms",
    "Trainer",
    "TrainState",
    "evaluate",
    "fit",
    "fit_seeds",
    "gae",
    "load_policy",
    "make_train",
    "seed_keys",
    "seed_programs",
]
