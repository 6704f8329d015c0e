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

Recurrent DDQN / QMIX (``recurrent = true``) run PyMARL's episode loop instead (``_episodes``):
one fresh episode per env per iteration, stored whole in a buffer of ``qlearning.buffer_episodes``
episodes, then ``qlearning.episode_updates`` updates on ``batch_episodes`` sampled episodes.

Where the env has per-step legal actions, the warm-up's random actions are uniform over the legal
ones, so the stored action is the one executed.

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

from pemjax.algorithms.qlearning import QLearning, RecurrentQLearning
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
            "qlearning": lambda cfg, env, s: (RecurrentQLearning if cfg.recurrent else QLearning)(
                cfg, env, mix=s.name == "qmix")}


@flax.struct.dataclass
class OffPolicyState:
    learner: Any        # the learner's parameters, targets and optimiser states
    buffer: Any         # flashbax TrajectoryBufferState (a ring of buffer_size transitions)
    env_state: Any
    obs: jax.Array
    key: jax.Array
    iteration: jax.Array


@flax.struct.dataclass
class EpisodeOffPolicyState(OffPolicyState):
    """A recurrent DDQN / QMIX run's state: ``OffPolicyState`` plus the env steps its episodes have
    really taken (``steps_taken``, int32; the padding after an episode's end not counted), which
    epsilon's schedule and the warm-up follow, as PyMARL's ``t_env`` (a separate class, so that
    feed-forward checkpoints keep their exact tree)."""
    steps_taken: jax.Array


class OffPolicy:
    def __init__(self, cfg: "Config", env):
        self.cfg, self.env = cfg, env
        algo = spec(cfg.algo)
        self.learner = LEARNERS[algo.learner](cfg, env, algo)
        self.guarded = self.learner.guarded
        self.steps_per_iteration = cfg.iteration_steps
        off = cfg.offpolicy
        self.dynamic_avail = hasattr(env, "avail_actions")
        self.recurrent = bool(cfg.recurrent)   # recurrent DDQN / QMIX: whole episodes, see _episodes
        if self.recurrent:
            q = cfg.qlearning
            self.groups, self.sampled = q.episode_updates, 1
            self.buffer = fbx.make_item_buffer(max_length=q.buffer_episodes, min_length=q.batch_episodes,
                                               sample_batch_size=q.batch_episodes, add_batches=True)
        else:
            self.groups, self.sampled = off.update_per_train * off.train_interval // off.policy_freq, off.policy_freq
            self.buffer = fbx.make_item_buffer(max_length=off.buffer_size, min_length=off.replay_batch_size,
                                               sample_batch_size=off.replay_batch_size, add_batches=True)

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

    def episode_like(self):
        """One stored episode of a recurrent run (shapes and dtypes): ``T = max_steps`` steps, the
        ``T + 1`` observations, global states (and legal actions) they saw, ``filled`` 1 on the
        steps that belong to the episode."""
        env, k, t = self.env, jax.random.PRNGKey(0), self.env.max_steps
        obs = jax.eval_shape(env.reset, k)[0]
        act = jax.eval_shape(env.sample_actions, k)
        z = lambda shape, dtype=jnp.float32: jnp.zeros(shape, dtype)
        out = {"obs": z((t + 1,) + obs.shape, obs.dtype), "gs": z((t + 1, env.global_state_dim)),
               "action": z((t,) + act.shape, act.dtype), "reward": z((t,)), "terminated": z((t,)), "filled": z((t,))}
        if self.dynamic_avail:
            out["avail"] = z((t + 1, env.num_agents, env.action_dim), bool)
        return out

    def init(self, key) -> OffPolicyState:
        k_learn, k_env, key = jax.random.split(key, 3)
        obs, env_state = jax.vmap(self.env.reset)(jax.random.split(k_env, self.cfg.num_envs))
        item = self.episode_like() if self.recurrent else self.transition_like()
        st = dict(learner=self.learner.init(k_learn), buffer=self.buffer.init(item), env_state=env_state, obs=obs,
                  key=key, iteration=jnp.zeros((), jnp.int32))
        if self.recurrent:
            return EpisodeOffPolicyState(**st, steps_taken=jnp.zeros((), jnp.int32))
        return OffPolicyState(**st)

    def _ends(self, term, trunc):
        """The stored ``terminated`` flag: the episode ended without a bootstrap (by termination, or
        also by truncation when ``bootstrap_truncated`` is off)."""
        end = jnp.any(term, axis=-1)
        if not self.cfg.offpolicy.bootstrap_truncated:
            end = jnp.logical_or(end, jnp.any(trunc, axis=-1))
        return end.astype(jnp.float32)

    def _avail(self, env_state):
        return jax.vmap(self.env.avail_actions)(env_state) if self.dynamic_avail else None

    def _random(self, key, avail):
        """The warm-up's uniformly random actions ``[E, N]``: the env's own sampler, or, where the env
        has per-step legal actions, uniform over each agent's legal ones (so that the stored action
        is the one the env executed, not an illegal index it replaced by its default)."""
        if avail is None:
            return jax.vmap(self.env.sample_actions)(jax.random.split(key, self.cfg.num_envs))
        legal = jnp.logical_and(jnp.asarray(self.env.action_mask), avail)
        return jax.random.categorical(key, jnp.where(legal, 0.0, -jnp.inf), axis=-1).astype(jnp.int32)

    def iteration(self, st: OffPolicyState):
        if self.recurrent:
            return self._episodes(st)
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
            random = self._random(k_rand, avail)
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
        steps0 = st.iteration * self.steps_per_iteration
        ls, metrics = self._learn(st, buffer, k_upd, done, ep_ret, cfg.offpolicy.buffer_size, steps0,
                                  steps0 + self.steps_per_iteration)
        return OffPolicyState(learner=ls, buffer=buffer, env_state=env_state, obs=obs, key=key,
                              iteration=st.iteration + 1), metrics

    def _learn(self, st: OffPolicyState, buffer, key, done, ep_ret, capacity: int, steps0, env_steps):
        """The iteration's updates on ``buffer`` (once the ``steps0`` env steps before the iteration
        reach the warm-up and the buffer can fill a batch) and its metrics: the learner's (means over
        the updates), the episodes that ended (``done``, ``ep_ret``), ``updating``, the buffer's fill
        (of ``capacity`` items) and epsilon (at ``env_steps``, the steps after the iteration)."""
        cfg, learner = self.cfg, self.learner
        ready = jnp.logical_and(steps0 >= cfg.offpolicy.warmup_steps, self.buffer.can_sample(buffer))

        def group(ls, k):
            k_sample, k_learn = jax.random.split(k)
            with jax.named_scope("sample"):
                batches = jax.vmap(lambda kk: self.buffer.sample(buffer, kk).experience)(
                    jax.random.split(k_sample, self.sampled))
            return learner.update(k_learn, ls, batches)

        with jax.named_scope("updates"):
            new_ls, met = jax.lax.scan(group, st.learner, jax.random.split(key, self.groups))
        ls = jax.tree_util.tree_map(lambda new, old: jnp.where(ready, new, old), new_ls, st.learner)
        met = {k: jnp.where(ready, jnp.mean(v), 0.0) for k, v in met.items()}
        n = jnp.sum(done)
        metrics = {**met, "episodes": n,
                   "train_return": jnp.where(n > 0, jnp.sum(jnp.where(done, ep_ret, 0.0)) / jnp.maximum(n, 1), jnp.nan),
                   "updating": ready.astype(jnp.float32),
                   "buffer_fill": jnp.where(buffer.is_full, 1.0, buffer.current_index / capacity)}
        if isinstance(learner, QLearning):
            metrics["epsilon"] = learner.epsilon(env_steps)
        return ls, metrics

    def _episodes(self, st: OffPolicyState):
        """A recurrent DDQN / QMIX iteration, PyMARL's episode runner: every env starts a fresh
        episode and runs ``max_steps`` steps, the agents' hidden states carried (zero at the start);
        the steps after the episode ended (the env auto-resets and goes on) are stored with
        ``filled = 0`` and counted in ``env_steps`` but not learned from, nor in ``steps_taken`` (the
        steps really taken, which epsilon's schedule and the warm-up follow). The ``num_envs`` episodes
        go into the buffer as whole items; then, once the warm-up is over and the buffer holds
        ``batch_episodes`` episodes, ``episode_updates`` updates on batches of ``batch_episodes``
        episodes sampled uniformly."""
        cfg, env, learner = self.cfg, self.env, self.learner
        e = cfg.num_envs
        key, k_reset, k_roll, k_upd = jax.random.split(st.key, 4)
        steps0 = st.steps_taken   # the steps really taken before (epsilon and the warm-up follow them)
        step_env, global_state = jax.vmap(env.step), jax.vmap(env.global_state)
        obs0, env_state0 = jax.vmap(env.reset)(jax.random.split(k_reset, e))
        h0 = learner.initial_state(e)

        def env_step(carry, xs):
            env_state, obs, h, alive, now = carry
            k = xs
            k_act, k_rand, k_env = jax.random.split(k, 3)
            avail = self._avail(env_state)
            kw = {} if avail is None else {"avail": avail}
            random = self._random(k_rand, avail)
            policy, h = learner.explore_step(k_act, st.learner, obs, h, jnp.zeros((e,), bool), now, **kw)
            action = jnp.where(now < cfg.offpolicy.warmup_steps, random, policy)
            gs = global_state(env_state)
            next_obs, env_state, reward, term, trunc, info = step_env(jax.random.split(k_env, e), env_state, action)
            filled = alive.astype(jnp.float32)   # padding (after the episode's end) stores reward 0, not terminal
            rec = {"obs": obs, "gs": gs, "action": action, "filled": filled,
                   "reward": team_reward(reward, cfg.reward_reduce) * cfg.offpolicy.reward_scale * filled,
                   "terminated": self._ends(term, trunc) * filled,
                   "next_obs": info["final_obs"], "next_gs": info["final_global_state"]}
            if self.dynamic_avail:
                rec["avail"], rec["next_avail"] = avail, info["final_avail"]
            ended = jnp.logical_and(alive, info["episode_done"])
            stats = (ended, info["episode_team_return"])
            now = now + jnp.sum(alive).astype(jnp.int32)
            return (env_state, next_obs, h, jnp.logical_and(alive, ~info["episode_done"]), now), (rec, stats)

        with jax.named_scope("collect"):
            (env_state, obs, _, _, taken), (rec, (done, ep_ret)) = jax.lax.scan(
                env_step, (env_state0, obs0, h0, jnp.ones((e,), bool), steps0), jax.random.split(k_roll, env.max_steps))
        # [T, E, ...] -> episodes [E, T(+1), ...]: observation t + 1 is the one step t reached
        ep = lambda first, nxt: jnp.swapaxes(jnp.concatenate([first[None], nxt], axis=0), 0, 1)
        episodes = {"obs": ep(rec["obs"][0], rec["next_obs"]), "gs": ep(rec["gs"][0], rec["next_gs"]),
                    **{k: jnp.swapaxes(rec[k], 0, 1) for k in ("action", "reward", "terminated", "filled")}}
        if self.dynamic_avail:
            episodes["avail"] = ep(rec["avail"][0], rec["next_avail"])
        buffer = self.buffer.add(st.buffer, episodes)
        ls, metrics = self._learn(st, buffer, k_upd, done, ep_ret, cfg.qlearning.buffer_episodes, steps0, taken)
        metrics.update(episode_length=jnp.mean(jnp.sum(episodes["filled"], axis=1)), steps_taken=taken)
        return EpisodeOffPolicyState(learner=ls, buffer=buffer, env_state=env_state, obs=obs, key=key,
                                     iteration=st.iteration + 1, steps_taken=taken), metrics

    def policy_state(self, batch: int):
        """A recurrent run's zero hidden states for ``batch`` environments, ``[batch, N, L, H]``; None
        for a feed-forward one."""
        return self.learner.initial_state(batch) if self.recurrent else None

    def policy_step(self, params, h, obs, start, avail=None):
        """The recurrent greedy policy: ``(actions, h')`` for ``obs [B, N, D]``, the hidden states ``h``
        and ``start [B]`` (True where ``obs`` starts an episode)."""
        return self.learner.act_step(params, obs, h, start, avail)

    def policy(self, params, obs, avail=None):
        if isinstance(self.learner, QLearning):
            return self.learner.act(params, obs, avail)
        return self.learner.act(params, obs)

    def policy_params(self, st: OffPolicyState):
        return self.learner.export(st.learner)["actor"]

    def export(self, st: OffPolicyState) -> Dict[str, Any]:
        return self.learner.export(st.learner)
