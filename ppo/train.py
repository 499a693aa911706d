"""PPO fused with race rollouts: `make_train(env, cfg) -> Trainer`, a pure function of a key.

Shapes: T rollout steps, W worlds, N racers, D observation size, A action size. With
`policy_sharing="separate"` every parameter, optimiser and normaliser leaf has a leading racer
axis N and is applied under `vmap`; with `shared` there is none.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import optax
from flax import struct

from mjx_race.base import Env, RaceState
from ppo import losses, networks
from ppo.config import PPOConfig
from ppo.gae import gae
from ppo.reward_scale import RewardScaler, scale_rewards


# The rollout's vmap over worlds is named: an env (or a wrapper, such as the tests' fault
# injection) can ask `jax.lax.axis_index(WORLD_AXIS)` which world of its seed it steps.
WORLD_AXIS = "worlds"


@struct.dataclass
class TrainState:
    actor: dict
    critic: dict
    opt_state: optax.OptState
    normalizer: networks.Normalizer
    env_state: RaceState  # [W] worlds
    key: jax.Array
    update: jax.Array  # [] int32, updates done
    reward_scaler: RewardScaler | None = None  # with cfg.normalize_rewards, else no leaves


@struct.dataclass
class Transition:
    """One rollout step of every world and racer; a rollout stacks them, each field [T, W, N, ...]."""

    raw_obs: jax.Array  # the env's observation, before normalisation
    obs: jax.Array  # normalised, as the policy saw it
    action: jax.Array
    log_prob: jax.Array
    value: jax.Array
    reward: jax.Array
    terminated: jax.Array  # the racer fell this step: its value after it is zero
    truncated: jax.Array  # the racer's time ran out: bootstrapped from final_obs
    raced: jax.Array  # the racer raced this step (a sample); a fallen one waits for its world
    done: jax.Array  # its world ended this step and reset
    final_obs: jax.Array  # the observation the step led to, before any reset
    nonfinite: jax.Array  # a non-finite action or physics state put the racer out
    episode_return: jax.Array  # the racer's episode so far, including this step
    episode_distance: jax.Array


@struct.dataclass
class Batch:
    """A rollout, each field [T, W, N, ...]."""

    obs: jax.Array  # normalised, as the policy saw it
    critic_obs: jax.Array
    action: jax.Array
    log_prob: jax.Array
    value: jax.Array
    advantage: jax.Array
    target: jax.Array
    weight: jax.Array


@dataclasses.dataclass(frozen=True)
class Trainer:
    """`init(key) -> TrainState`, `train_step(state) -> (state, metrics)`, `train(key)`: pure and jittable;
    `run(state, k)` jits k updates at a time, the same numbers as k calls of `train_step`."""

    env: Env
    cfg: PPOConfig

    def __post_init__(self):
        self.cfg.validate(self.env.num_racers)
        if self.cfg.distribution == "beta" and not bool(jnp.all(jnp.isfinite(self.env.action_high))):
            raise ValueError("distribution='beta' needs a bounded (box) action space")

    # ------------------------------------------------------------ building blocks

    @property
    def separate(self) -> bool:
        return self.cfg.policy_sharing == "separate"

    @functools.cached_property
    def actor_net(self):
        c = self.cfg
        return networks.Actor(c.hidden_sizes, self.env.action_size, c.distribution, c.init_log_std, c.input_norm)

    @functools.cached_property
    def critic_net(self):
        return networks.Critic(self.cfg.hidden_sizes, self.cfg.input_norm)

    @functools.cached_property
    def optimizer(self):
        c = self.cfg
        steps = c.num_updates * c.num_epochs * c.num_minibatches
        lr = optax.linear_schedule(c.learning_rate, 0.0, steps) if c.anneal_lr else c.learning_rate
        return optax.chain(optax.clip_by_global_norm(c.max_grad_norm), optax.adam(lr, eps=1e-5))

    def per_racer(self, f, tree, *xs, racer_axis=-2):
        """f(tree, *xs) with racer-axis xs [..., N, ...]; vmapped over racers when `separate`."""
        if not self.separate:
            return f(tree, *xs)
        axis = [x.ndim + racer_axis if racer_axis < 0 else racer_axis for x in xs]
        return jax.vmap(f, in_axes=(0, *axis), out_axes=min(axis))(tree, *xs)

    def agent_major(self, x: jax.Array) -> jax.Array:
        """Rollout [T, W, N, ...] -> each agent's flat batch: [N, T * W, ...] when `separate`,
        [T * W * N, ...] when `shared`."""
        if self.separate:
            return jnp.moveaxis(x, 2, 0).reshape((x.shape[2], -1) + x.shape[3:])
        return x.reshape((-1,) + x.shape[3:])

    def critic_obs(self, obs: jax.Array) -> jax.Array:
        """[..., N, D] -> the critic's input: own obs, or own then rivals' ([..., N, N * D])."""
        if self.cfg.critic_input == "local":
            return obs
        n = obs.shape[-2]
        rolled = [jnp.roll(obs, -i, axis=-2).reshape(obs.shape[:-2] + (-1,)) for i in range(n)]
        return jnp.stack(rolled, axis=-2)

    def _head(self, actor, obs):
        return self.per_racer(self.actor_net.apply, actor, obs)

    def _value(self, critic, critic_obs):
        return self.per_racer(lambda p, o: self.critic_net.apply(p, o), critic, critic_obs)

    def normalize(self, normalizer, obs):
        """Observations [..., N, D] as the policy sees them (the running normaliser, per racer
        when `separate`; with `rival_obs="fixed_scale"` the competitive part at its fixed scale)."""
        normed = self.per_racer(lambda nz, o: nz(o), normalizer, obs) if self.cfg.normalize_obs else obs
        if self.cfg.rival_obs == "fixed_scale":
            scale = networks.rival_scale(self.env.obs_slots, self.cfg.rival_x_scale, self.cfg.rival_v_scale)
            return networks.fixed_scale_rivals(obs, normed, scale)
        return normed

    def _dist(self, head):
        return networks.distribution(self.cfg.distribution, head, self.env.action_low, self.env.action_high)

    # ------------------------------------------------------------ init

    def init(self, key: jax.Array, competition: jax.Array | int | None = None) -> TrainState:
        """A fresh state; `competition` (index in `mjx_race.COMPETITION_MODES`, default the env's)
        is data, so that one compiled program serves every competition mode."""
        env, n = self.env, self.env.num_racers
        key, env_key, actor_key, critic_key = jax.random.split(key, 4)
        worlds = jax.random.split(env_key, self.cfg.num_worlds)
        env_state = jax.vmap(env.reset, in_axes=(0, None))(worlds, competition)
        obs = jnp.zeros((env.obs_size,))
        critic_in = self.critic_obs(jnp.zeros((n, env.obs_size)))[0]

        def init_one(k_actor, k_critic):
            actor = self.actor_net.init(k_actor, obs)
            critic = self.critic_net.init(k_critic, critic_in)
            return actor, critic, self.optimizer.init((actor, critic)), networks.Normalizer.create(env.obs_size)

        if self.separate:
            actor, critic, opt, norm = jax.vmap(init_one)(jax.random.split(actor_key, n), jax.random.split(critic_key, n))
        else:
            actor, critic, opt, norm = init_one(actor_key, critic_key)
        scaler = RewardScaler.create(self.cfg.num_worlds, n) if self.cfg.normalize_rewards else None
        return TrainState(actor, critic, opt, norm, env_state, key, jnp.array(0, jnp.int32), scaler)

    # ------------------------------------------------------------ rollout

    def _rollout(self, state: TrainState):
        """T steps of W worlds: (new env state, key, the rollout: a Transition [T, W, N, ...])."""

        def step(carry, key):
            env_state = carry
            obs = self.normalize(state.normalizer, env_state.obs)
            head = self._head(state.actor, obs)
            action, log_prob = self._dist(head).sample_and_log_prob(seed=key)
            value = self._value(state.critic, self.critic_obs(obs))
            nxt = jax.vmap(self.env.step, axis_name=WORLD_AXIS)(env_state, action)
            out = Transition(
                raw_obs=env_state.obs,
                obs=obs,
                action=action,
                log_prob=log_prob,
                value=value,
                reward=nxt.reward,
                terminated=nxt.terminated,
                truncated=nxt.truncated,
                raced=nxt.raced,
                done=jnp.broadcast_to(nxt.done[:, None], nxt.raced.shape),
                final_obs=nxt.final_obs,
                nonfinite=nxt.nonfinite,
                episode_return=nxt.episode.episode_return,
                episode_distance=nxt.episode.distance,
            )
            return nxt, out

        key, rollout_key = jax.random.split(state.key)
        keys = jax.random.split(rollout_key, self.cfg.rollout_length)
        env_state, out = jax.lax.scan(step, state.env_state, keys)
        return env_state, key, out

    def _batch(self, state: TrainState, out: Transition, reward: jax.Array) -> Batch:
        """The rollout `out` with advantages and value targets of `reward` [T, W, N] (its own,
        or scaled)."""
        c = self.cfg
        final = self.normalize(state.normalizer, out.final_obs)
        next_value = self._value(state.critic, self.critic_obs(final))
        adv, target = gae(reward, out.value, next_value, out.terminated, _episode_end(out), out.raced, c.gamma, c.gae_lambda)
        return Batch(
            out.obs, self.critic_obs(out.obs), out.action, out.log_prob, out.value, adv, target, out.raced.astype(jnp.float32)
        )

    # ------------------------------------------------------------ update

    def _loss(self, params, batch: Batch):
        actor, critic = params
        c = self.cfg
        head = self.actor_net.apply(actor, batch.obs)
        log_prob = self._dist(head).log_prob(batch.action)
        adv = losses.normalize(batch.advantage, batch.weight) if c.normalize_advantages else batch.advantage
        pg, clip_frac = losses.policy_loss(log_prob, batch.log_prob, adv, batch.weight, c.clip_eps)
        v_loss = losses.value_loss(self.critic_net.apply(critic, batch.critic_obs), batch.target, batch.weight)
        # Without an entropy bonus the entropy is only reported: its gradient (for a Beta, through
        # the trigamma function) would be computed and then multiplied by zero.
        ent_head = head if c.ent_coef else jax.lax.stop_gradient(head)
        entropy = losses.weighted_mean(
            networks.entropy(c.distribution, ent_head, self.env.action_low, self.env.action_high), batch.weight
        )
        log_ratio = log_prob - batch.log_prob
        approx_kl = losses.weighted_mean(jnp.exp(log_ratio) - 1 - log_ratio, batch.weight)
        total = pg + c.vf_coef * v_loss - c.ent_coef * entropy
        return total, dict(policy_loss=pg, value_loss=v_loss, entropy=entropy, approx_kl=approx_kl, clip_fraction=clip_frac)

    def _sgd(self, actor, critic, opt_state, batch: Batch, key):
        """num_epochs x num_minibatches gradient steps of one agent on its flat batch [B, ...]."""
        c = self.cfg

        def sgd_step(carry, minibatch):
            params, opt = carry
            grads, info = jax.grad(self._loss, has_aux=True)(params, minibatch)
            updates, opt = self.optimizer.update(grads, opt, params)
            return (optax.apply_updates(params, updates), opt), info

        def epoch(carry, k):
            if c.num_minibatches == 1:  # a full-batch gradient does not depend on the order
                return jax.lax.scan(sgd_step, carry, jax.tree.map(lambda x: x[None], batch))
            perm = jax.random.permutation(k, batch.weight.shape[0])
            shuffled = jax.tree.map(lambda x: x[perm].reshape((c.num_minibatches, -1) + x.shape[1:]), batch)
            return jax.lax.scan(sgd_step, carry, shuffled)

        (params, opt_state), info = jax.lax.scan(epoch, ((actor, critic), opt_state), jax.random.split(key, c.num_epochs))
        return params[0], params[1], opt_state, jax.tree.map(jnp.mean, info)

    def train_step(self, state: TrainState) -> tuple[TrainState, dict]:
        """One rollout and one PPO update: (new state, metrics of scalars)."""
        env_state, key, out = self._rollout(state)
        return self._learn(state, env_state, key, out)

    def _learn(self, state: TrainState, env_state: RaceState, key: jax.Array, out: Transition):
        """The PPO update on a rollout `out` that led to `env_state`: (new state, metrics)."""
        scaler, reward = state.reward_scaler, out.reward
        if self.cfg.normalize_rewards:
            if scaler is None:
                raise ValueError(
                    "cfg.normalize_rewards=True, but the state has no reward_scaler (`init` makes one under this config)"
                )
            scaler, reward = scale_rewards(scaler, reward, _episode_end(out), out.raced, self.cfg.gamma)
        batch = self._batch(state, out, reward)
        key, fit_key = jax.random.split(key)
        flat = jax.tree.map(self.agent_major, batch)
        sgd = jax.vmap(self._sgd, in_axes=(0, 0, 0, 0, None)) if self.separate else self._sgd
        actor, critic, opt_state, info = sgd(state.actor, state.critic, state.opt_state, flat, fit_key)
        normalizer = self._update_normalizer(state.normalizer, out)
        new = TrainState(actor, critic, opt_state, normalizer, env_state, key, state.update + 1, scaler)
        return new, self._metrics(state, out, batch, jax.tree.map(jnp.mean, info))

    def _update_normalizer(self, normalizer, out):
        if not self.cfg.normalize_obs:
            return normalizer
        obs = self.agent_major(out.raw_obs)
        weight = self.agent_major(out.raced.astype(jnp.float32))
        if self.separate:
            return jax.vmap(networks.Normalizer.update)(normalizer, obs, weight)
        return normalizer.update(obs, weight)

    def _metrics(self, state, out, batch: Batch, info: dict) -> dict:
        c, n = self.cfg, self.env.num_racers
        # a racer's episode ends where it falls, is truncated, or its world resets under it
        ended = ((out.terminated | out.truncated | out.done) & out.raced).astype(jnp.float32)
        var_t = jnp.var(batch.target, where=batch.weight > 0)
        explained = 1 - jnp.var(batch.target - batch.value, where=batch.weight > 0) / (var_t + 1e-8)
        updates_done = (state.update + 1).astype(jnp.float32)
        return dict(
            info,
            explained_variance=explained,
            learning_rate=c.learning_rate * (1 - state.update / c.num_updates) if c.anneal_lr else c.learning_rate,
            episode_return=losses.weighted_mean(out.episode_return, ended),
            episode_distance=losses.weighted_mean(out.episode_distance, ended),
            episodes=jnp.sum(ended),
            **c.samples_after(updates_done, n),
            active_fraction=jnp.mean(batch.weight),
            # racers put out by a non-finite action, physics state or observation (env.step)
            nonfinite=jnp.sum(out.nonfinite).astype(jnp.float32),
        )

    # ------------------------------------------------------------ whole runs

    @functools.partial(jax.jit, static_argnums=(0, 2))
    def run(self, state: TrainState, num_updates: int):
        """`num_updates` updates in one compiled program; metrics stacked [num_updates]."""
        return jax.lax.scan(lambda s, _: self.train_step(s), state, None, length=num_updates)

    def train(self, key: jax.Array):
        """The whole run: (final state, metrics [num_updates]). Pure; `jax.vmap` over keys works."""
        return jax.lax.scan(lambda s, _: self.train_step(s), self.init(key), None, length=self.cfg.num_updates)


def _episode_end(out: Transition) -> jax.Array:
    """[T, W, N] a racer's episode ends where it falls, is truncated, or its world resets."""
    return out.terminated | out.truncated | out.done


def make_train(env: Env, cfg: PPOConfig) -> Trainer:
    return Trainer(env, cfg)
