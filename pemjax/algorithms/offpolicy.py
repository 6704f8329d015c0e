"""The off-policy family: MATD3, HATD3, MASAC (continuous), DDQN and QMIX (discrete), behind the
protocol of ``pemjax.algorithms.base``, with a flashbax replay buffer in the state.

One iteration, HARL's off-policy loop:

1. ``train_interval`` steps of the ``num_envs`` vmapped environments: uniformly random actions
   until the run has taken ``warmup_steps`` environment steps, then the learner's exploring
   policy (TD3: Gaussian noise; SAC: sampling; Q-learning: epsilon-greedy); every transition
   ``(o, s, a, r, terminated, o', s')`` goes into the buffer, ``o'`` / ``s'`` being the state the step
   reached before any auto-reset (truncated episodes bootstrap from it, terminated ones do not;
   ``bootstrap_truncated = false`` stores truncations as terminal too);
2. once the run had taken ``warmup_steps`` steps before this iteration, ``update_per_train x train_interval`` updates (HARL's count: on average
   ``update_per_train`` per vectorised step) in groups of ``policy_freq`` (TD3's delayed actor;
   1 otherwise), each on batches of ``replay_batch_size`` transitions sampled uniformly from the
   filled part of the buffer.

The team reward stored is ``cfg.reward_reduce`` over the agents' rewards (the MPE configs use the
sum, as HARL's MPE wrapper does) times ``reward_scale`` (1 by default). The buffer is part of
the checkpointed state: bitwise resume includes it, and its memory (``buffer_size`` transitions per
run) is checked before anything runs.
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Any, Dict

import flashbax as fbx
import flax.struct
import jax
import jax.numpy as jnp

from pemjax.algorithms.qlearning import QLearning
from pemjax.algorithms.registry import spec
from pemjax.algorithms.sac import SAC
from pemjax.algorithms.td3 import TD3
from pemjax.core.rollout import team_reward

if TYPE_CHECKING:
    from pemjax.config import Config

#: the registry's ``AlgoSpec.learner`` -> the learner, built from the config, the env and the spec
#: (HATD3 is TD3 with ``sequential``; QMIX is Q-learning with the mixer)
LEARNERS = {"td3": lambda cfg, env, s: TD3(cfg, env, sequential=s.sequential),
            "sac": lambda cfg, env, s: SAC(cfg, env),
            "qlearning": lambda cfg, env, s: QLearning(cfg, env, mix=s.name == "qmix")}


@flax.struct.dataclass
class OffPolicyState:
    learner: Any        # the learner's parameters, targets and optimiser states
    buffer: Any         # flashbax TrajectoryBufferState (a ring of buffer_size transitions)
    env_state: Any
    obs: jax.Array
    key: jax.Array
    iteration: jax.Array


class OffPolicy:
    def __init__(self, cfg: "Config", env):
        self.cfg, self.env = cfg, env
        algo = spec(cfg.algo)
        self.learner = LEARNERS[algo.learner](cfg, env, algo)
        self.guarded = self.learner.guarded
        self.steps_per_iteration = cfg.iteration_steps
        off = cfg.offpolicy
        self.groups = off.update_per_train * off.train_interval // off.policy_freq
        self.buffer = fbx.make_item_buffer(max_length=off.buffer_size, min_length=off.replay_batch_size,
                                           sample_batch_size=off.replay_batch_size, add_batches=True)
        self.dynamic_avail = hasattr(env, "avail_actions")

    def transition_like(self):
        """One transition (shapes and dtypes), what the buffer stores per environment step."""
        env, k = self.env, jax.random.PRNGKey(0)
        obs, st = jax.eval_shape(env.reset, k)
        act = jax.eval_shape(env.sample_actions, k)
        z = lambda s: jnp.zeros(s.shape, s.dtype)
        gs = jnp.zeros((env.global_state_dim,))
        out = {"obs": z(obs), "gs": gs, "action": z(act), "reward": jnp.zeros(()), "terminated": jnp.zeros(()),
               "next_obs": z(obs), "next_gs": gs}
        if self.dynamic_avail:   # the legal actions of the next state, for the targets' maxima
            out["next_avail"] = jnp.zeros((env.num_agents, env.action_dim), bool)
        return out

    def init(self, key) -> OffPolicyState:
        k_learn, k_env, key = jax.random.split(key, 3)
        obs, env_state = jax.vmap(self.env.reset)(jax.random.split(k_env, self.cfg.num_envs))
        return OffPolicyState(learner=self.learner.init(k_learn), buffer=self.buffer.init(self.transition_like()),
                              env_state=env_state, obs=obs, key=key, iteration=jnp.zeros((), jnp.int32))

    def _ends(self, term, trunc):
        """The stored ``terminated`` flag: the episode ended without a bootstrap (by termination, or
        also by truncation when ``bootstrap_truncated`` is off)."""
        end = jnp.any(term, axis=-1)
        if not self.cfg.offpolicy.bootstrap_truncated:
            end = jnp.logical_or(end, jnp.any(trunc, axis=-1))
        return end.astype(jnp.float32)

    def _avail(self, env_state):
        return jax.vmap(self.env.avail_actions)(env_state) if self.dynamic_avail else None

    def iteration(self, st: OffPolicyState):
        cfg, env, learner = self.cfg, self.env, self.learner
        key, k_roll, k_upd = jax.random.split(st.key, 3)
        steps0 = st.iteration * self.steps_per_iteration        # env steps this run took before
        step_env, global_state = jax.vmap(env.step), jax.vmap(env.global_state)

        def env_step(carry, xs):
            env_state, obs, buffer = carry
            t, k = xs
            k_act, k_rand, k_env = jax.random.split(k, 3)
            now = steps0 + t * cfg.num_envs
            avail = self._avail(env_state)
            kw = {} if avail is None else {"avail": avail}
            random = jax.vmap(env.sample_actions)(jax.random.split(k_rand, cfg.num_envs))
            policy = learner.explore(k_act, st.learner, obs, now, **kw)
            action = jnp.where(now < cfg.offpolicy.warmup_steps, random, policy)
            gs = global_state(env_state)
            next_obs, env_state, reward, term, trunc, info = step_env(jax.random.split(k_env, cfg.num_envs),
                                                                       env_state, action)
            tr = {"obs": obs, "gs": gs, "action": action,
                  "reward": team_reward(reward, cfg.reward_reduce) * cfg.offpolicy.reward_scale,
                  "terminated": self._ends(term, trunc),
                  "next_obs": info["final_obs"], "next_gs": info["final_global_state"]}
            if self.dynamic_avail:
                tr["next_avail"] = info["final_avail"]
            buffer = self.buffer.add(buffer, tr)
            stats = (info["episode_done"], info["episode_team_return"])
            return (env_state, next_obs, buffer), stats

        xs = (jnp.arange(cfg.offpolicy.train_interval), jax.random.split(k_roll, cfg.offpolicy.train_interval))
        with jax.named_scope("collect"):   # the scopes label ops for benchmarks/profile_trace.py
            (env_state, obs, buffer), (done, ep_ret) = jax.lax.scan(env_step, (st.env_state, st.obs, st.buffer), xs)

        # updates, once warm-up is over and the buffer can fill a batch (the same for every seed of a
        # run; under vmap the branch is a select, so the skipped updates are computed and dropped)
        # HARL's order: warm-up steps first, then one train_interval of exploring steps, then updates
        env_steps = steps0 + self.steps_per_iteration
        ready = jnp.logical_and(steps0 >= cfg.offpolicy.warmup_steps, self.buffer.can_sample(buffer))

        def group(ls, k):
            k_sample, k_learn = jax.random.split(k)
            with jax.named_scope("sample"):
                batches = jax.vmap(lambda kk: self.buffer.sample(buffer, kk).experience)(
                    jax.random.split(k_sample, cfg.offpolicy.policy_freq))
            return learner.update(k_learn, ls, batches)

        with jax.named_scope("updates"):
            new_ls, met = jax.lax.scan(group, st.learner, jax.random.split(k_upd, self.groups))
        ls = jax.tree_util.tree_map(lambda new, old: jnp.where(ready, new, old), new_ls, st.learner)
        met = {k: jnp.where(ready, jnp.mean(v), 0.0) for k, v in met.items()}
        n = jnp.sum(done)
        metrics = {**met, "episodes": n,
                   "train_return": jnp.where(n > 0, jnp.sum(jnp.where(done, ep_ret, 0.0)) / jnp.maximum(n, 1), jnp.nan),
                   "updating": ready.astype(jnp.float32),
                   "buffer_fill": jnp.where(buffer.is_full, 1.0, buffer.current_index / cfg.offpolicy.buffer_size)}
        if isinstance(learner, QLearning):
            metrics["epsilon"] = learner.epsilon(env_steps)
        return OffPolicyState(learner=ls, buffer=buffer, env_state=env_state, obs=obs, key=key,
                              iteration=st.iteration + 1), metrics

    def policy(self, params, obs, avail=None):
        if isinstance(self.learner, QLearning):
            return self.learner.act(params, obs, avail)
        return self.learner.act(params, obs)

    def policy_params(self, st: OffPolicyState):
        return self.learner.export(st.learner)["actor"]

    def export(self, st: OffPolicyState) -> Dict[str, Any]:
        return self.learner.export(st.learner)
