"""Pure-JAX PPO with GAE, fused with `mjx_race` rollouts (see README.md)."""

from ppo.config import PPOConfig
from ppo.evaluate import evaluate
from ppo.gae import gae
from ppo.loop import fit
from ppo.train import Trainer, TrainState, make_train

__all__ = ["PPOConfig", "Trainer", "TrainState", "evaluate", "fit", "gae", "make_train"]
