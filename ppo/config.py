"""PPO hyperparameters, with the paper's values as defaults, and the named presets (docs/cpu_preset.md)."""

from __future__ import annotations

import dataclasses
from typing import Any, Literal, get_args

PolicySharing = Literal["shared", "separate"]
CriticInput = Literal["local", "global"]
Distribution = Literal["gaussian", "beta"]
RivalObs = Literal["running", "fixed_scale"]
InputNorm = Literal["none", "layernorm"]
POLICY_SHARING: tuple[str, ...] = get_args(PolicySharing)
CRITIC_INPUTS: tuple[str, ...] = get_args(CriticInput)
DISTRIBUTIONS: tuple[str, ...] = get_args(Distribution)
RIVAL_OBS: tuple[str, ...] = get_args(RivalObs)
INPUT_NORMS: tuple[str, ...] = get_args(InputNorm)


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """Every PPO setting of a run. Shape-setting fields are static; the rest are plain scalars."""

    hidden_sizes: tuple[int, ...] = (64, 64)
    """Hidden layer widths of the actor and of the critic (tanh activations)."""
    distribution: Distribution = "gaussian"
    """`gaussian` (learned state-independent log-std) or `beta` (for box action spaces)."""
    init_log_std: float = 0.0
    """Initial log standard deviation of the Gaussian policy."""
    learning_rate: float = 5e-4
    """Adam step size at the first update."""
    anneal_lr: bool = True
    """Decay the learning rate linearly to 0 over the run."""
    clip_eps: float = 0.2
    """PPO ratio clip."""
    gamma: float = 0.995
    """Discount factor."""
    gae_lambda: float = 0.95
    """GAE lambda."""
    num_epochs: int = 15
    """Gradient steps per update on the whole batch (per minibatch when `num_minibatches` > 1)."""
    num_minibatches: int = 1
    """Minibatches per epoch; the paper updates on the whole batch (1)."""
    ent_coef: float = 0.01
    """Entropy bonus coefficient."""
    vf_coef: float = 0.5
    """Value loss coefficient."""
    max_grad_norm: float = 10.0
    """Global gradient-norm clip."""
    normalize_advantages: bool = True
    """Standardise advantages over the batch's active transitions."""
    normalize_obs: bool = True
    """Running mean / variance normalisation of observations."""
    rival_obs: RivalObs = "running"
    """How the competitive slots (the last 2 x obs_slots entries, [x_j - x_i, v_j - v_i] per rival)
    reach the networks: `running`, standardised by the running normaliser like every entry (with
    `normalize_obs`); `fixed_scale`, divided by a fixed physical scale instead (`rival_x_scale`,
    `rival_v_scale`) and clipped as normalised entries are, the normaliser's statistics of them
    unused. Zero slots (Decent, the solo evaluation) read zero either way."""
    rival_x_scale: float = 1.0
    """With `rival_obs="fixed_scale"`: the forward gap, in metres, that reads 1 (the default: about
    a body length); gaps past OBS_CLIP times it read as OBS_CLIP."""
    rival_v_scale: float = 1.0
    """With `rival_obs="fixed_scale"`: the speed difference, in m/s, that reads 1."""
    input_norm: InputNorm = "none"
    """An input normalisation layer at the front of the actor and the critic: `none`, or
    `layernorm` (`flax.linen.LayerNorm` over the whole observation, learned scale and bias, as the
    authors' MAPPO config's `USE_FEATURE_NORMALIZATION`); with `normalize_obs=False` it replaces
    the running normaliser."""
    normalize_rewards: bool = False
    """Divide rewards by the running std of each racer's discounted return before GAE (CleanRL's
    and SB3's MuJoCo PPO; `ppo.reward_scale`). Evaluation and recorded returns stay unscaled."""
    rollout_length: int = 1000
    """Environment steps per world per update (T)."""
    num_worlds: int = 15
    """Race worlds stepped in parallel per seed (W)."""
    total_env_steps: int = 30_000_000
    """Environment steps of a run (world steps, not robot samples)."""
    policy_sharing: PolicySharing = "shared"
    """`shared`: one actor-critic and one batch for all racers; `separate`: one per racer."""
    critic_input: CriticInput = "local"
    """`local`: the critic sees the racer's own obs; `global`: its own then its rivals' obs."""
    eval_episodes: int = 4
    """Deterministic evaluation episodes (single-racer env) per evaluation."""
    final_eval_episodes: int = 0
    """Episodes of the evaluation after the run's last update (`num_updates`), the run's endpoint;
    0: `eval_episodes`, as every evaluation was before this field."""

    @property
    def env_steps_per_update(self) -> int:
        return self.rollout_length * self.num_worlds

    def samples_after(self, updates, num_racers: int) -> dict:
        """{env_steps, robot_samples} after `updates` updates (int or array) of an N-racer race:
        the one rule every record uses."""
        env_steps = updates * self.env_steps_per_update
        return {"env_steps": env_steps, "robot_samples": env_steps * num_racers}

    @property
    def last_eval_episodes(self) -> int:
        """Episodes of the evaluation after the last update: final_eval_episodes, else eval_episodes."""
        return self.final_eval_episodes or self.eval_episodes

    @property
    def num_updates(self) -> int:
        """Updates of a run: total_env_steps / env_steps_per_update, a whole number (else an error,
        never a silent floor that would train on fewer steps than asked)."""
        self._check_total()
        return self.total_env_steps // self.env_steps_per_update

    def _check_total(self) -> None:
        """Raises ValueError unless total_env_steps is a positive multiple of env_steps_per_update,
        naming both and the nearest valid totals."""
        total, per_update = self.total_env_steps, self.env_steps_per_update
        if total >= per_update and total % per_update == 0:
            return
        below = max(1, total // per_update) * per_update
        nearest = sorted({below, below + per_update} if total > below else {below})
        options = " or ".join(f"{t:_} ({t // per_update} update{'s' * (t > per_update)})" for t in nearest)
        raise ValueError(
            f"total_env_steps={total:_} is not a whole number of updates of env_steps_per_update="
            f"{per_update:_} (rollout_length={self.rollout_length} x num_worlds={self.num_worlds}); "
            f"nearest valid total_env_steps: {options}"
        )

    def validate(self, num_racers: int) -> None:
        """Raises ValueError naming a field whose value cannot work (total_env_steps included: it
        must be a whole number of updates)."""
        choices = {
            "policy_sharing": POLICY_SHARING,
            "critic_input": CRITIC_INPUTS,
            "distribution": DISTRIBUTIONS,
            "rival_obs": RIVAL_OBS,
            "input_norm": INPUT_NORMS,
        }
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name}={getattr(self, name)!r}; allowed: {list(allowed)}")
        for name in ("rollout_length", "num_worlds", "num_epochs", "num_minibatches", "eval_episodes"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("rival_x_scale", "rival_v_scale"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0 (a physical scale), got {getattr(self, name)}")
        if self.final_eval_episodes < 0:
            raise ValueError(f"final_eval_episodes must be >= 0 (0: eval_episodes), got {self.final_eval_episodes}")
        samples = self.env_steps_per_update * (num_racers if self.policy_sharing == "shared" else 1)
        if samples % self.num_minibatches:
            raise ValueError(
                f"num_minibatches={self.num_minibatches} does not divide the batch of {samples} "
                f"samples (rollout_length x num_worlds x racers per agent)"
            )
        self._check_total()

    def to_record(self) -> dict:
        """The config as a JSON record holds it (tuples as lists): what `from_dict` reads back,
        and what a record's config is compared with."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, raw: dict) -> "PPOConfig":
        """The config of a JSON record (`dataclasses.asdict` of one): lists back to tuples."""
        fields: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in raw.items()}
        return cls(**fields)

    def replace(self, **changes) -> "PPOConfig":
        """A copy with `changes`; an unknown field is an error listing the fields."""
        fields = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(set(changes) - fields)
        if unknown:
            raise ValueError(f"unknown PPOConfig field(s) {unknown}; allowed: {sorted(fields)}")
        return dataclasses.replace(self, **changes)


PAPER = PPOConfig()
"""The paper's settings: 15 worlds x 1000 steps per update, 15 epochs on the whole batch,
Adam 5e-4 annealed, entropy 0.01, 30M env steps."""

CPU_1M = PAPER.replace(
    rollout_length=128,
    num_worlds=16,
    num_minibatches=32,
    num_epochs=10,
    learning_rate=3e-4,
    ent_coef=0.0,
    total_env_steps=1_024_000,
)
"""The `cpu` budget's preset: PPO that learns within 1M env steps (the published 1M-step PPO
settings' batch, minibatches, epochs, step size and no entropy bonus; the paper's discount, GAE
lambda, clip, network and normalisation): 320 gradient steps per 2048 env steps, where the paper's
full-batch epochs make 15 per update and, cut to 1M steps, end far below published PPO (docs/cpu_preset.md:
"The cpu preset" has the tuning)."""

CPU_1M_TASK_FIELDS = {"MultiAnt": {"init_log_std": -0.5}}
"""Where one task's `cpu` preset differs from CPU_1M, and why. Ant: its control cost (0.5 per unit
of squared action, over 8 actuators; Hopper's is 0.001) makes the exploration noise of a std-1
policy cost more per step than the healthy reward of 1: CPU_1M's Ant seeds stayed near 100 for
400k steps. From Tianshou's initial log std of -0.5 (std 0.61) they learned from the start and
return 1289 and 1956 in Gymnasium against CPU_1M's 787 and 878 (docs/cpu_preset.md). The
`paper` budget has no per-task fields."""

PRESETS = {"paper": PAPER, "cpu": CPU_1M}
"""Every named configuration; grids start from one and override only the run's own fields."""
