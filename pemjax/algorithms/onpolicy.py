"""The on-policy family: HAPPO, HAA2C, HATRPO, MAPPO and their PEM variants, behind the protocol
of ``pemjax.algorithms.base``.

One iteration: rollout (a ``lax.scan`` over time, environments vmapped) -> GAE that bootstraps
truncated episodes from their final state and stops at terminal ones -> advantages normalised
once -> actor update (HAPPO/HAA2C: agents one after another in a fresh random order, gradient
steps, ``pemjax.algorithms.actor``; HATRPO: the same order, one trust-region step per agent,
``pemjax.algorithms.trpo``; MAPPO: one shared actor, all agents at once; PEM in the loop) ->
critic update (``pemjax.algorithms.critic``).
"""
from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Any, Dict

import flax.struct
import jax
import jax.numpy as jnp
import optax

from pemjax.core import valuenorm as VN
from pemjax.algorithms.actor import ActorUpdate, entropy_note
from pemjax.algorithms.critic import CriticUpdate
from pemjax.algorithms.registry import spec
from pemjax.algorithms.trpo import TrustRegionUpdate
from pemjax.core.networks import Actor, Critic, Policy, Seq
from pemjax.core.rollout import (ActorSet, RecurrentCarry, chunk_starts, chunked, episode_stats, gae, rollout,
                                 rollout_recurrent)

if TYPE_CHECKING:
    from pemjax.config import Config


@flax.struct.dataclass
class TrainState:
    actor_params: Any
    critic_params: Any
    actor_opt: Any
    critic_opt: Any
    pem: Any
    vnorm: VN.ValueNormState
    env_state: Any
    obs: jax.Array
    key: jax.Array
    iteration: jax.Array


@flax.struct.dataclass
class RecurrentTrainState(TrainState):
    """A recurrent run's state: ``TrainState`` plus the hidden states carried between rollouts
    (a separate class, so that feed-forward checkpoints keep their exact tree)."""
    rnn: RecurrentCarry


def optimizer(cfg: "Config", lr: float) -> optax.GradientTransformation:
    return optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(lr, eps=cfg.onpolicy.adam_eps))


class OnPolicy:
    """Static pieces of an on-policy run (networks, optimisers, update rules), built once."""

    #: losses, entropy, PEM term and gradient norms: finite in every healthy iteration
    guarded = ("actor_objective", "critic_loss", "entropy", "pem_term", "actor_grad_norm", "critic_grad_norm")

    def __init__(self, cfg: "Config", env):
        self.cfg, self.env = cfg, env
        self.recurrent = bool(cfg.recurrent)
        layers = cfg.recurrent_layers if self.recurrent else 0
        policy = Policy(Actor(action_dim=env.action_dim, continuous=env.continuous, hidden=tuple(cfg.hidden),
                              activation=cfg.activation, layer_norm=cfg.layer_norm, std_x_coef=cfg.onpolicy.std_x_coef,
                              std_y_coef=cfg.onpolicy.std_y_coef, recurrent_layers=layers), continuous=env.continuous)
        self.actors = ActorSet(policy=policy, num_agents=env.num_agents, shared=not cfg.sequential,
                               obs_mask=env.obs_mask, action_mask=env.action_mask)
        self.critic = Critic(hidden=tuple(cfg.hidden), activation=cfg.activation, layer_norm=cfg.layer_norm,
                             recurrent_layers=layers)
        self.actor_tx = optimizer(cfg, cfg.actor_lr)
        self.critic_tx = optimizer(cfg, cfg.critic_lr)
        self.trust_region = spec(cfg.algo).learner == "trust_region"
        if self.trust_region:   # no optimizer: the actor state carries an empty opt_state
            self.actor_update = TrustRegionUpdate.from_config(cfg, self.actors)
        else:
            self.actor_update = ActorUpdate.from_config(cfg, self.actors, self.actor_tx)
        self.critic_update = CriticUpdate.from_config(cfg, self.critic, self.critic_tx)
        self.steps_per_iteration = cfg.batch_size

    @property
    def notes(self):
        """Lines the runner prints at start (read from a family built with concrete values: in a
        sweep the first point's; a family built on traced hyperparameters never formats them)."""
        cfg = self.cfg
        note = entropy_note(cfg.onpolicy.entropy_measure, self.actor_update.entropy_scale, cfg.onpolicy.entropy_coef,
                            cfg.pem.mode != "off")
        return (note,) if note else ()

    def init(self, key) -> TrainState:
        cfg, env = self.cfg, self.env
        k_actor, k_critic, k_env, key = jax.random.split(key, 4)
        actor_params = self.actors.init(k_actor)
        critic_params = self.critic.init_params(k_critic, env.global_state_dim)
        if self.trust_region:
            actor_opt = ()
        elif self.actors.shared:
            actor_opt = self.actor_tx.init(actor_params)
        else:
            actor_opt = jax.vmap(self.actor_tx.init)(actor_params)
        obs, env_state = jax.vmap(env.reset)(jax.random.split(k_env, cfg.num_envs))
        ts = TrainState(actor_params=actor_params, critic_params=critic_params, actor_opt=actor_opt,
                        critic_opt=self.critic_tx.init(critic_params), pem=self.actor_update.init_pem(actor_params),
                        vnorm=VN.valuenorm_init(), env_state=env_state, obs=obs, key=key,
                        iteration=jnp.zeros((), jnp.int32))
        if self.recurrent:
            fields = {f.name: getattr(ts, f.name) for f in dataclasses.fields(ts)}
            ts = RecurrentTrainState(**fields, rnn=self.initial_carry(cfg.num_envs))
        return ts

    def initial_carry(self, batch: int):
        """Zero hidden states for ``batch`` environments whose next observation starts an episode
        (None for feed-forward networks)."""
        if not self.recurrent:
            return None
        return RecurrentCarry(actor_h=self.actors.initial_state(batch),
                              critic_h=jnp.zeros((batch,) + self.critic.state_shape), start=jnp.ones((batch,), bool))

    def iteration(self, ts: TrainState):
        cfg, env = self.cfg, self.env
        key, k_roll, k_actor, k_critic = jax.random.split(ts.key, 4)
        # the named scopes label the compiled ops for benchmarks/profile_trace.py (metadata only)
        with jax.named_scope("rollout"):
            if self.recurrent:
                env_state, obs, rnn, traj = rollout_recurrent(
                    env, self.actors, self.critic, ts.actor_params, ts.critic_params, ts.env_state, ts.obs, ts.rnn,
                    k_roll, cfg.onpolicy.rollout_len, cfg.reward_reduce)
            else:
                env_state, obs, traj = rollout(env, self.actors, self.critic, ts.actor_params, ts.critic_params,
                                               ts.env_state, ts.obs, k_roll, cfg.onpolicy.rollout_len,
                                               cfg.reward_reduce)
        with jax.named_scope("gae"):
            values = VN.denormalize(ts.vnorm, traj.value, cfg.onpolicy.value_norm)
            boot = traj.next_value if self.recurrent else self.critic.apply(ts.critic_params, traj.final_global_state)
            next_values = VN.denormalize(ts.vnorm, boot, cfg.onpolicy.value_norm)
            adv, returns = gae(values, traj.reward, next_values, traj.terminated.astype(jnp.float32),
                               traj.truncated, cfg.gamma, cfg.onpolicy.gae_lambda)

        flat, obs_in, gs_in = self.samples(traj)
        adv_f = flat(adv)
        update = self.actor_update.sequential if cfg.sequential else self.actor_update.simultaneous
        with jax.named_scope("actor_update"):
            adv_n = (adv_f - jnp.mean(adv_f)) / (jnp.std(adv_f) + 1e-5)   # once per iteration
            actor_params, actor_opt, pem_state, a_met = update(
                k_actor, ts.actor_params, ts.actor_opt, ts.pem, obs_in, flat(traj.action),
                flat(traj.log_prob), adv_n, avail=None if traj.avail is None else flat(traj.avail))
        with jax.named_scope("critic_update"):
            critic_params, critic_opt, vnorm, c_met = self.critic_update(
                k_critic, ts.critic_params, ts.critic_opt, ts.vnorm, gs_in, flat(traj.value), flat(returns))

        ts = ts.replace(actor_params=actor_params, critic_params=critic_params, actor_opt=actor_opt,
                        critic_opt=critic_opt, pem=pem_state, vnorm=vnorm, env_state=env_state, obs=obs, key=key,
                        iteration=ts.iteration + 1)
        if self.recurrent:
            ts = ts.replace(rnn=rnn)
        metrics = {**episode_stats(traj), **a_met, **c_met, "advantage_std": jnp.std(adv_f),
                   "value_mean": jnp.mean(values)}
        return ts, metrics

    def samples(self, traj, chunk: int | None = None):
        """``(flat, obs_in, gs_in)``: ``flat`` maps a rollout array ``[T, E, ...]`` to the updates'
        samples, ``obs_in`` / ``gs_in`` the actors' and the critic's inputs. Feed-forward: samples are
        the ``T x E`` steps. Recurrent: samples are whole chunks of ``chunk`` (default
        ``data_chunk_length``) steps, ``[E * T / chunk, chunk, ...]``, and the inputs ``Seq``s that
        start from the hidden states stored at each chunk's first step."""
        if not self.recurrent:
            t_len, n_env = traj.reward.shape
            flat = lambda x: x.reshape((t_len * n_env,) + x.shape[2:])
            return flat, flat(traj.obs), flat(traj.global_state)
        c_len = chunk or self.cfg.onpolicy.data_chunk_length
        flat = lambda x: chunked(x, c_len)
        starts = flat(traj.start)
        return (flat, Seq(x=flat(traj.obs), h0=chunk_starts(traj.actor_h, c_len), start=starts),
                Seq(x=flat(traj.global_state), h0=chunk_starts(traj.critic_h, c_len), start=starts))

    def policy(self, params, obs, avail=None):
        """Gaussian mean / argmax over each agent's valid (and, given ``avail``, legal) actions."""
        return self.actors.act(None, params, obs, deterministic=True, avail=avail)[0]

    def policy_state(self, batch: int):
        """The deterministic policy's initial hidden states for ``batch`` environments, ``[batch, N,
        L, H]``; None for a feed-forward policy (``policy`` is then stateless)."""
        return self.actors.initial_state(batch) if self.recurrent else None

    def policy_step(self, params, h, obs, start, avail=None):
        """The recurrent deterministic policy: ``(actions, h')`` for ``obs [B, N, D]`` given the
        hidden states ``h`` and ``start [B]`` (True where ``obs`` starts an episode)."""
        a, _, h = self.actors.act_step(None, params, obs, h, start, deterministic=True, avail=avail)
        return a, h

    def policy_params(self, ts: TrainState):
        return ts.actor_params

    def export(self, ts: TrainState) -> Dict[str, Any]:
        return {"actor": ts.actor_params, "critic": ts.critic_params, "value_norm": ts.vnorm}
