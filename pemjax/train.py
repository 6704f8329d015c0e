"""The training engine: one chunk function for every algorithm family, and ``make_train``.

``Engine(cfg)`` builds the environment and the algorithm family of ``cfg.algo`` (any object of
the protocol in ``pemjax.algorithms.base``) and owns everything generic:

- ``step_for(hp)(state, seed_index)``: the family's ``iteration`` plus the engine's own metrics
  (``iteration``, ``env_steps``, ``nonfinite_params`` for the NaN guard);
- ``evaluate(params, key)``: the deterministic policy on ``eval_episodes`` fresh episodes;
- ``chunk(n_blocks, rem)``: ``n_blocks`` evaluation blocks of ``eval_every`` iterations (then one
  of ``rem``), each ending with an evaluation, as one ``lax.scan`` over iterations with the
  evaluation in a ``lax.cond`` (per seed; vmap it over seeds).

``make_train(cfg)`` is the whole run as one chunk: ``jax.jit(jax.vmap(make_train(cfg)))(keys)``.
The CLI runs the same chunk function over several chunks so that it can checkpoint between them
(``CompiledChunks``, ``pemjax.host.runner``).
"""
from __future__ import annotations

import time
from functools import partial
from typing import Any, Callable, Dict, List, Optional, Tuple

import jax
import jax.numpy as jnp
import numpy as np

import envs
from envs.wrappers import AutoResetWrapper, EpisodeStatsWrapper
from pemjax import algorithms
from pemjax.config import Config, validate

#: ``callback(kind, seed_index, metrics)`` with kind "iter" or "eval", called host-side
Callback = Callable[[str, Any, Dict[str, Any]], None]
#: per-seed step ``(state, seed_index) -> (state, metrics)``
Step = Callable[[Any, jax.Array], Tuple[Any, Dict[str, jax.Array]]]


def count_nonfinite(tree) -> jax.Array:
    """Number of NaN/inf entries in a pytree (the NaN guard reads it every iteration)."""
    return sum(jnp.sum(~jnp.isfinite(x)) for x in jax.tree_util.tree_leaves(tree)).astype(jnp.int32)


def make_env(cfg: Config):
    """The training environment: registry env inside auto-reset and episode statistics."""
    return EpisodeStatsWrapper(AutoResetWrapper(envs.make(cfg.env, **dict(cfg.env_kwargs))))


class Engine:
    """The generic part of a run, built once from a config.

    ``callback`` (optional) receives every iteration's and evaluation's metrics through
    ``jax.debug.callback``; it must not affect results (progress display, timing).
    ``wrap_step`` (optional) replaces each run's step by ``wrap_step(step)``, a function of the
    same signature, inside the compiled loop: instrumentation, or fault injection in tests.
    ``family`` (optional) is a class implementing ``pemjax.algorithms.base.Algorithm``, built as
    ``family(cfg, env)``, to train instead of the registered family of ``cfg.algo`` (an
    algorithm of your own, before it is registered)."""

    def __init__(self, cfg: Config, callback: Optional[Callback] = None,
                 wrap_step: Optional[Callable[[Step], Step]] = None, family: Optional[Callable] = None):
        self.cfg = cfg = validate(cfg)
        self.env = env = make_env(cfg)
        self._family = family if family is not None else (lambda c, e: algorithms.make(c, e))
        #: the family built from the config (with a sweep: from its first point); static facts
        #: (shapes, steps_per_iteration, guarded, export) are the same at every point
        self.algo = self._family(cfg.at_point(cfg.sweep_points()[0]), env)
        self.sweep_keys = tuple(sorted(cfg.sweep))
        self.callback = callback
        self.every = min(cfg.eval_every, cfg.num_iterations)
        self._wrap_step = wrap_step
        k = jax.random.PRNGKey(0)
        _, st = jax.eval_shape(env.reset, k)
        info = jax.eval_shape(lambda s: env.step(k, s, env.sample_actions(k))[5], st)
        self.has_normalized_return = "episode_normalized_return" in info
        self.has_won = "episode_won" in info
        #: the env's extra end-of-episode diagnostics (``episode_metrics``), reported as eval_<name>
        self.episode_metrics = tuple(getattr(env, "episode_metrics", ()))

    # ---- hyperparameters -----------------------------------------------------------------------
    def hparams(self) -> Dict[str, np.ndarray]:
        """The swept values of every run, ``{key: [num_runs]}`` (run r = point r // seeds, seed
        r % seeds); {} without a sweep."""
        points, seeds = self.cfg.sweep_points(), self.cfg.seeds
        return {k: np.repeat(np.array([p[k] for p in points], np.float32), seeds) for k in self.sweep_keys}

    def algo_for(self, hp: Dict[str, Any]):
        """The family with the swept hyperparameters ``hp`` (traced scalars) in place of the
        config's values; the config's own family when there is no sweep."""
        if not hp:
            return self.algo
        return self._family(self.cfg.at_point(hp), self.env)

    def init(self, key, hp: Optional[Dict[str, Any]] = None):
        return self.algo_for(hp or {}).init(key)

    def step_for(self, hp: Optional[Dict[str, Any]] = None) -> Step:
        """The per-run step ``(state, seed_index) -> (state, metrics)`` with hyperparameters ``hp``:
        the family's iteration plus the engine's metrics, wrapped by ``wrap_step`` if given."""
        algo = self.algo_for(hp or {})

        def step(state, seed_index):
            del seed_index  # the same computation for every run; wrappers may use it
            state, metrics = algo.iteration(state)
            metrics = {**metrics, "nonfinite_params": count_nonfinite(algo.export(state)),
                       "iteration": state.iteration, "env_steps": state.iteration * algo.steps_per_iteration}
            return state, metrics

        return self._wrap_step(step) if self._wrap_step is not None else step

    # ---- evaluation ----------------------------------------------------------------------------
    def evaluate(self, params, key, algo=None) -> Dict[str, jax.Array]:
        """Deterministic policy (of ``algo``, default the config's family), ``eval_episodes`` fresh
        episodes: the mean (and std) team return of each environment's first episode, and the
        normalized return and the win rate if the env reports them."""
        env, cfg = self.env, self.cfg
        algo = algo or self.algo
        avail_of = jax.vmap(env.avail_actions) if hasattr(env, "avail_actions") else None
        k_reset, k_run = jax.random.split(key)
        obs, state = jax.vmap(env.reset)(jax.random.split(k_reset, cfg.eval_episodes))
        zeros = jnp.zeros((cfg.eval_episodes,))
        names = self.episode_metrics
        # a recurrent policy carries its hidden states (zeroed where an episode starts); else ()
        recurrent = getattr(algo, "recurrent", False)
        rnn0 = (algo.policy_state(cfg.eval_episodes), jnp.ones((cfg.eval_episodes,), bool)) if recurrent else ()

        def body(carry, k):
            (state, obs, seen, ret, norm, won, extra), rnn = carry
            avail = None if avail_of is None else avail_of(state)
            if recurrent:
                action, h = algo.policy_step(params, rnn[0], obs, rnn[1], avail)
            else:
                action = algo.policy(params, obs, avail)
            obs, state, _, _, _, info = jax.vmap(env.step)(jax.random.split(k, cfg.eval_episodes), state, action)
            if recurrent:
                rnn = (h, info["episode_done"])
            first = jnp.logical_and(info["episode_done"], jnp.logical_not(seen))
            ret = jnp.where(first, info["episode_team_return"], ret)
            if "episode_normalized_return" in info:
                norm = jnp.where(first, info["episode_normalized_return"], norm)
            if "episode_won" in info:
                won = jnp.where(first, info["episode_won"].astype(jnp.float32), won)
            extra = {n: jnp.where(first, info[f"episode_{n}"], extra[n]) for n in names}
            return ((state, obs, jnp.logical_or(seen, first), ret, norm, won, extra), rnn), None

        init = (state, obs, jnp.zeros((cfg.eval_episodes,), bool), zeros, zeros, zeros, {n: zeros for n in names})
        ((_, _, seen, ret, norm, won, extra), _), _ = jax.lax.scan(body, (init, rnn0),
                                                                    jax.random.split(k_run, env.max_steps))
        # every registered env ends an episode within max_steps; statistics use completed ones only
        n = jnp.maximum(jnp.sum(seen), 1)
        mean = jnp.sum(jnp.where(seen, ret, 0.0)) / n
        out = {"eval_return": mean,
               "eval_return_std": jnp.sqrt(jnp.sum(jnp.where(seen, (ret - mean) ** 2, 0.0)) / n),
               "eval_completed": jnp.mean(seen.astype(jnp.float32))}
        if self.has_normalized_return:
            out["eval_normalized_return"] = jnp.sum(jnp.where(seen, norm, 0.0)) / n
        if self.has_won:
            out["eval_win_rate"] = jnp.sum(jnp.where(seen, won, 0.0)) / n
        for name in names:
            out[f"eval_{name}"] = jnp.sum(jnp.where(seen, extra[name], 0.0)) / n
        return out

    # ---- the chunk function ----------------------------------------------------------------------
    def chunk(self, n_blocks: int, rem: int):
        """``chunk(state, seed_index, hp={}) -> (state, metrics [iters], eval [evals])`` for one run
        (``hp``: its swept hyperparameters, traced; see ``hparams``):
        ``n_blocks`` blocks of ``eval_every`` iterations then one of ``rem`` (if > 0), every block
        ending with a deterministic evaluation.

        One ``lax.scan`` over all the chunk's iterations, with the evaluation in a ``lax.cond`` on
        a flag of the scan's inputs: the flag is a constant, the same for every seed, so under
        ``vmap`` the cond stays a branch (not a select that would evaluate every iteration), and
        the iteration and the evaluation are each compiled once, however the chunk divides into
        blocks."""
        every, callback, steps = self.every, self.callback, self.algo.steps_per_iteration
        total = n_blocks * every + rem
        is_eval = np.zeros(total, bool)
        is_eval[every - 1::every] = True
        is_eval[-1] = True
        eval_at = np.flatnonzero(is_eval)

        def chunk(state, seed_index, hp=None):
            hp = hp or {}
            algo, step = self.algo_for(hp), self.step_for(hp)

            def evaluate(state):
                k_eval, key = jax.random.split(state.key)
                with jax.named_scope("evaluate"):
                    ev = self.evaluate(algo.policy_params(state), k_eval, algo)
                ev["eval_iteration"] = state.iteration
                ev["env_steps"] = state.iteration * steps
                if callback is not None:
                    jax.debug.callback(lambda i, m: callback("eval", i, m), seed_index, ev)
                return state.replace(key=key), ev

            ev_like = jax.eval_shape(lambda s: evaluate(s)[1], state)

            def skip(state):
                return state, jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape, a.dtype), ev_like)

            def one_iter(state, eval_now):
                state, met = step(state, seed_index)
                if callback is not None:
                    jax.debug.callback(lambda i, m: callback("iter", i, m), seed_index, met)
                state, ev = jax.lax.cond(eval_now, evaluate, skip, state)
                return state, (met, ev)

            state, (met, ev) = jax.lax.scan(one_iter, state, jnp.asarray(is_eval))
            ev = jax.tree_util.tree_map(lambda x: x[eval_at], ev)
            return state, met, ev

        return chunk


def make_train(cfg: Config, callback: Optional[Callback] = None, family: Optional[Callable] = None):
    """Build ``train(key, seed_index=0, hp=None) -> {"state", "metrics", "eval"}`` (pure,
    jittable, vmappable): the whole run as one chunk of ``Engine.chunk``. With a sweep in ``cfg``,
    vmap over ``hp = train.engine.hparams()`` (one entry per run) as well.

    ``metrics``: per-iteration arrays ``[num_iterations]``; ``eval``: arrays ``[num_evals]`` with
    ``eval_iteration``. ``callback(kind, seed_index, metrics)`` (kind "iter" or "eval") is invoked
    host-side through ``jax.debug.callback`` if given; it must not affect results. On CPU, set
    ``jax.config.update("jax_cpu_enable_async_dispatch", False)`` when using a callback (as
    ``pemjax.host.runner`` does): callbacks from a long-running CPU computation can otherwise hang
    (jax-ml/jax#25861). ``family``: see ``Engine``."""
    engine = Engine(cfg, callback=callback, family=family)
    chunk = engine.chunk(*divmod(engine.cfg.num_iterations, engine.every))

    def train(key, seed_index=0, hp=None):
        state, met, ev = chunk(engine.init(key, hp), seed_index, hp)
        return {"state": state, "metrics": met, "eval": ev}

    train.engine = engine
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


class CompiledChunks:
    """``Engine.chunk`` vmapped over runs (seeds x sweep points), jitted, compiled once per chunk
    shape and reused.

    ``init(keys)`` builds the stacked state of all runs (``keys [runs, 2]``); ``run(state, run_ids,
    n_blocks, rem)`` runs one chunk and returns ``(state, metrics [R, iters], eval [R, evals])``;
    the runs' swept hyperparameters (``engine.hparams()``) are inputs of the compiled call, so a
    sweep compiles once. ``compile_time_s`` sums the compiles so far."""

    def __init__(self, engine: Engine, sharding=None):
        self.engine = engine
        hp = engine.hparams()
        if sharding is not None and hp:
            from pemjax.host.devices import put_on
            hp = put_on(hp, sharding)
        self.hp = hp
        # every input and output has the run axis first: with a sharding, pin all of them to it, so
        # that a chunk's output state is exactly the next chunk's expected input
        self._jit = jax.jit if sharding is None else partial(jax.jit, in_shardings=sharding, out_shardings=sharding)
        init = self._jit(jax.vmap(engine.init))
        self.init = (lambda keys: init(keys, self.hp)) if hp else init
        self._compiled: Dict[Tuple[int, int], Any] = {}
        self.compile_time_s = 0.0

    def compiled(self, state, run_ids, n_blocks: int, rem: int):
        if (n_blocks, rem) not in self._compiled:
            t0 = time.perf_counter()
            chunk = self.engine.chunk(n_blocks, rem)
            if self.hp:
                fn = self._jit(jax.vmap(chunk)).lower(state, run_ids, self.hp).compile()
                self._compiled[(n_blocks, rem)] = lambda s, i: fn(s, i, self.hp)
            else:
                self._compiled[(n_blocks, rem)] = self._jit(jax.vmap(chunk)).lower(state, run_ids).compile()
            self.compile_time_s += time.perf_counter() - t0
        return self._compiled[(n_blocks, rem)]

    def run(self, state, run_ids, n_blocks: int, rem: int):
        return self.compiled(state, run_ids, n_blocks, rem)(state, run_ids)
