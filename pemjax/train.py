"""``train = make_train(config)``: the whole run as one pure, jittable function of a key.

``jax.jit(jax.vmap(train))(keys)`` trains every seed at once. Inside: an outer ``lax.scan`` over
evaluation blocks, each a ``lax.scan`` over ``eval_every`` training iterations followed by a
deterministic evaluation (nested scans instead of a ``cond``, which under ``vmap`` would run the
evaluation every iteration). An iteration = rollout (inner scan over time, envs vmapped) -> GAE ->
actors (HAPPO/HAA2C sequential or MAPPO simultaneous, PEM in the loop) -> critic.
Metrics leave the device only through the optional ``callback`` (``jax.debug.callback``).
"""
from __future__ import annotations

import time
from typing import Any, Callable, Dict, List, Optional, Tuple

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax

import envs
from envs.wrappers import AutoResetWrapper, EpisodeStatsWrapper
from pemjax import valuenorm as VN
from pemjax.algorithms import ActorUpdate, CriticUpdate
from pemjax.config import Config, validate
from pemjax.networks import Actor, Critic, Policy
from pemjax.rollout import ActorSet, episode_stats, gae, rollout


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


def _count_nonfinite(tree) -> jax.Array:
    """Number of NaN/inf entries in a pytree (the NaN guard reads it every iteration)."""
    return sum(jnp.sum(~jnp.isfinite(x)) for x in jax.tree_util.tree_leaves(tree)).astype(jnp.int32)


def make_env(cfg: Config):
    """The training environment: registry env inside auto-reset and episode statistics."""
    return EpisodeStatsWrapper(AutoResetWrapper(envs.make(cfg.env, **dict(cfg.env_kwargs))))


def _optimizer(cfg: Config, lr: float) -> optax.GradientTransformation:
    return optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(lr, eps=cfg.adam_eps))


class Trainer:
    """Static pieces of a run (networks, optimizers, update rules), built once from a config."""

    def __init__(self, cfg: Config):
        self.cfg = validate(cfg)
        self.env = make_env(cfg)
        env = self.env
        policy = Policy(Actor(action_dim=env.action_dim, continuous=env.continuous, hidden=tuple(cfg.hidden),
                              activation=cfg.activation, layer_norm=cfg.layer_norm, std_x_coef=cfg.std_x_coef,
                              std_y_coef=cfg.std_y_coef), continuous=env.continuous)
        self.actors = ActorSet(policy=policy, num_agents=env.num_agents, shared=not cfg.sequential,
                               obs_mask=env.obs_mask, action_mask=env.action_mask)
        self.critic = Critic(hidden=tuple(cfg.hidden), activation=cfg.activation, layer_norm=cfg.layer_norm)
        self.actor_tx = _optimizer(cfg, cfg.actor_lr)
        self.critic_tx = _optimizer(cfg, cfg.critic_lr)
        self.actor_update = ActorUpdate.from_config(cfg, self.actors, self.actor_tx)
        self.critic_update = CriticUpdate.from_config(cfg, self.critic, self.critic_tx)
        k = jax.random.PRNGKey(0)
        _, st = jax.eval_shape(env.reset, k)
        info = jax.eval_shape(lambda s: env.step(k, s, env.sample_actions(k))[5], st)
        self.has_normalized_return = "episode_normalized_return" in info

    # ---- state ------------------------------------------------------------------------------
    def init(self, key) -> TrainState:
        cfg, env = self.cfg, self.env
        k_actor, k_critic, k_env, key = jax.random.split(key, 4)
        actor_params = self.actors.init(k_actor)
        critic_params = self.critic.init(k_critic, jnp.zeros((env.global_state_dim,)))
        if self.actors.shared:
            actor_opt = self.actor_tx.init(actor_params)
        else:
            actor_opt = jax.vmap(self.actor_tx.init)(actor_params)
        obs, env_state = jax.vmap(env.reset)(jax.random.split(k_env, cfg.num_envs))
        return TrainState(actor_params=actor_params, critic_params=critic_params, actor_opt=actor_opt,
                          critic_opt=self.critic_tx.init(critic_params), pem=self.actor_update.init_pem(actor_params),
                          vnorm=VN.valuenorm_init(), env_state=env_state, obs=obs, key=key,
                          iteration=jnp.zeros((), jnp.int32))

    # ---- one training iteration ------------------------------------------------------------------
    def iteration(self, ts: TrainState, seed_index=0):
        cfg, env = self.cfg, self.env
        key, k_roll, k_actor, k_critic = jax.random.split(ts.key, 4)
        env_state, obs, traj = rollout(env, self.actors, self.critic, ts.actor_params, ts.critic_params,
                                       ts.env_state, ts.obs, k_roll, cfg.rollout_len, cfg.reward_reduce)
        t_len, n_env = traj.reward.shape
        values = VN.denormalize(ts.vnorm, traj.value, cfg.value_norm)
        next_values = VN.denormalize(ts.vnorm, self.critic.apply(ts.critic_params, traj.final_global_state),
                                     cfg.value_norm)
        adv, returns = gae(values, traj.reward, next_values, traj.terminated.astype(jnp.float32),
                           traj.truncated, cfg.gamma, cfg.gae_lambda)

        flat = lambda x: x.reshape((t_len * n_env,) + x.shape[2:])
        adv_f = flat(adv)
        adv_n = (adv_f - jnp.mean(adv_f)) / (jnp.std(adv_f) + 1e-5)   # once per iteration
        if cfg.fault_nan_iteration:  # fault injection for the NaN guard's tests (static: off = no op)
            hit = jnp.logical_and(ts.iteration + 1 == cfg.fault_nan_iteration, seed_index == cfg.fault_nan_seed)
            adv_n = jnp.where(hit, jnp.nan, adv_n)
        update = self.actor_update.sequential if cfg.sequential else self.actor_update.simultaneous
        actor_params, actor_opt, pem_state, a_met = update(
            k_actor, ts.actor_params, ts.actor_opt, ts.pem, flat(traj.obs), flat(traj.action),
            flat(traj.log_prob), adv_n)
        critic_params, critic_opt, vnorm, c_met = self.critic_update(
            k_critic, ts.critic_params, ts.critic_opt, ts.vnorm, flat(traj.global_state), flat(traj.value),
            flat(returns))

        ts = TrainState(actor_params=actor_params, critic_params=critic_params, actor_opt=actor_opt,
                        critic_opt=critic_opt, pem=pem_state, vnorm=vnorm, env_state=env_state, obs=obs, key=key,
                        iteration=ts.iteration + 1)
        metrics = {**episode_stats(traj), **a_met, **c_met, "advantage_std": jnp.std(adv_f),
                   "value_mean": jnp.mean(values), "nonfinite_params": _count_nonfinite((actor_params, critic_params)),
                   "iteration": ts.iteration,
                   "env_steps": ts.iteration * cfg.batch_size}
        return ts, metrics

    # ---- evaluation ----------------------------------------------------------------------------
    def evaluate(self, actor_params, key) -> Dict[str, jax.Array]:
        """Deterministic policy (Gaussian mean / argmax), ``eval_episodes`` fresh episodes; returns
        the mean team return of each environment's first episode (and normalized return if the env
        reports one)."""
        env, cfg = self.env, self.cfg
        k_reset, k_run = jax.random.split(key)
        obs, state = jax.vmap(env.reset)(jax.random.split(k_reset, cfg.eval_episodes))
        zeros = jnp.zeros((cfg.eval_episodes,))

        def body(carry, k):
            state, obs, seen, ret, norm = carry
            action, _ = self.actors.act(None, actor_params, obs, deterministic=True)
            obs, state, _, _, _, info = jax.vmap(env.step)(jax.random.split(k, cfg.eval_episodes), state, action)
            first = jnp.logical_and(info["episode_done"], jnp.logical_not(seen))
            ret = jnp.where(first, info["episode_team_return"], ret)
            if "episode_normalized_return" in info:
                norm = jnp.where(first, info["episode_normalized_return"], norm)
            return (state, obs, jnp.logical_or(seen, first), ret, norm), None

        init = (state, obs, jnp.zeros((cfg.eval_episodes,), bool), zeros, zeros)
        (_, _, seen, ret, norm), _ = jax.lax.scan(body, init, jax.random.split(k_run, env.max_steps))
        # every registered env ends an episode within max_steps; statistics use completed ones only
        n = jnp.maximum(jnp.sum(seen), 1)
        mean = jnp.sum(jnp.where(seen, ret, 0.0)) / n
        out = {"eval_return": mean,
               "eval_return_std": jnp.sqrt(jnp.sum(jnp.where(seen, (ret - mean) ** 2, 0.0)) / n),
               "eval_completed": jnp.mean(seen.astype(jnp.float32))}
        if self.has_normalized_return:
            out["eval_normalized_return"] = jnp.sum(jnp.where(seen, norm, 0.0)) / n
        return out


def _run_blocks(tr: Trainer, callback, ts: TrainState, seed_index, every: int, n_blocks: int, rem: int):
    """``n_blocks`` blocks of ``every`` iterations then one of ``rem`` (if > 0); every block ends with a
    deterministic evaluation. Returns ``(ts, metrics [iters], eval [evals])``.

    One ``lax.scan`` over all the chunk's iterations, with the evaluation in a ``lax.cond`` on a
    flag of the scan's inputs: the flag is a constant, the same for every seed, so under ``vmap``
    the cond stays a branch (not a select that would evaluate every iteration), and the iteration
    and the evaluation are each compiled once, however the chunk divides into blocks."""
    cfg = tr.cfg
    total = n_blocks * every + rem
    is_eval = np.zeros(total, bool)
    is_eval[every - 1::every] = True
    is_eval[-1] = True
    eval_at = np.flatnonzero(is_eval)

    def evaluate(ts):
        k_eval, key = jax.random.split(ts.key)
        ev = tr.evaluate(ts.actor_params, k_eval)
        ev["eval_iteration"] = ts.iteration
        ev["env_steps"] = ts.iteration * cfg.batch_size
        if callback is not None:
            jax.debug.callback(lambda i, m: callback("eval", i, m), seed_index, ev)
        return ts.replace(key=key), ev

    ev_like = jax.eval_shape(lambda t: evaluate(t)[1], ts)

    def skip(ts):
        return ts, jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape, a.dtype), ev_like)

    def one_iter(ts, eval_now):
        ts, met = tr.iteration(ts, seed_index)
        if callback is not None:
            jax.debug.callback(lambda i, m: callback("iter", i, m), seed_index, met)
        ts, ev = jax.lax.cond(eval_now, evaluate, skip, ts)
        return ts, (met, ev)

    ts, (met, ev) = jax.lax.scan(one_iter, ts, jnp.asarray(is_eval))
    ev = jax.tree_util.tree_map(lambda x: x[eval_at], ev)
    return ts, met, ev


def make_train(cfg: Config, callback: Optional[Callable[[str, Any, Dict[str, Any]], None]] = None):
    """Build ``train(key, seed_index=0) -> {"state", "metrics", "eval"}`` (pure, jittable, vmappable).

    ``metrics``: per-iteration arrays ``[num_iterations]``; ``eval``: arrays ``[num_evals]`` with
    ``eval_iteration``. ``callback(kind, seed_index, metrics)`` (kind "iter" or "eval") is invoked
    host-side through ``jax.debug.callback`` if given; it must not affect results. On CPU, set
    ``jax.config.update("jax_cpu_enable_async_dispatch", False)`` when using a callback (as
    ``pemjax.runner`` does): callbacks from a long-running CPU computation can otherwise hang
    (jax-ml/jax#25861)."""
    tr = Trainer(cfg)
    cfg = tr.cfg
    n_iter = cfg.num_iterations
    every = min(cfg.eval_every, n_iter)
    n_blocks, rem = divmod(n_iter, every)

    def train(key, seed_index=0):
        ts, met, ev = _run_blocks(tr, callback, tr.init(key), seed_index, every, n_blocks, rem)
        return {"state": ts, "metrics": met, "eval": ev}

    train.trainer = tr
    return train


def chunk_plan(cfg: Config, start: int = 0) -> List[Tuple[int, int]]:
    """The chunks ``(n_blocks, rem)`` that take a run from iteration ``start`` to the end.

    A chunk is ``cfg.chunk_iterations`` iterations (the whole run when 0): whole evaluation blocks, so
    evaluations fall on the same iterations however the run is cut. Only the last chunk may be
    shorter (one more compile); a run of at most ``cfg.chunk_iterations`` iterations is one chunk
    (its last evaluation block may be partial). ``start`` must be a chunk boundary (a checkpoint's
    iteration)."""
    n = cfg.num_iterations
    every = min(cfg.eval_every, n)
    size = cfg.chunk_iterations if 0 < cfg.chunk_iterations < n else n
    if size < n:   # a run that fits one chunk is one chunk, even when n is not a multiple of every
        size = max(every, size - size % every)
    if start % every and start != n:
        raise ValueError(f"iteration {start} is not a chunk boundary (eval_every={every})")
    plan, it = [], start
    while it < n:
        length = min(size, n - it)
        plan.append(divmod(length, every))
        it += length
    return plan


class ChunkedTrain:
    """The run as a sequence of compiled chunks over all seeds (``pemjax.runner`` checkpoints
    between them). ``init(keys)`` builds the stacked ``TrainState``; ``chunk(ts, seed_ids, n_blocks,
    rem)`` runs one chunk and returns ``(ts, metrics [S, iters], eval [S, evals])``. Each distinct
    chunk shape compiles once and is reused."""

    def __init__(self, cfg: Config, callback: Optional[Callable[[str, Any, Dict[str, Any]], None]] = None):
        self.trainer = tr = Trainer(cfg)
        self.cfg = tr.cfg
        self.callback = callback
        self.every = min(self.cfg.eval_every, self.cfg.num_iterations)
        self.init = jax.jit(jax.vmap(tr.init))
        self._compiled: Dict[Tuple[int, int], Any] = {}
        self.compile_time_s = 0.0

    def _fn(self, n_blocks: int, rem: int):
        tr, cb, every = self.trainer, self.callback, self.every

        def chunk(ts, seed_index):
            return _run_blocks(tr, cb, ts, seed_index, every, n_blocks, rem)
        return jax.vmap(chunk)

    def compiled(self, ts, seed_ids, n_blocks: int, rem: int):
        if (n_blocks, rem) not in self._compiled:
            t0 = time.perf_counter()
            self._compiled[(n_blocks, rem)] = jax.jit(self._fn(n_blocks, rem)).lower(ts, seed_ids).compile()
            self.compile_time_s += time.perf_counter() - t0
        return self._compiled[(n_blocks, rem)]

    def chunk(self, ts, seed_ids, n_blocks: int, rem: int):
        return self.compiled(ts, seed_ids, n_blocks, rem)(ts, seed_ids)
