"""``load_policy(run_dir)``: a trained run's deterministic policy and the environment it learned.

The run directory is what ``pemjax train`` wrote (``config.json``, ``params.msgpack``). The policy
is a jitted pure function of observations: ``act(obs, avail=None)`` with ``obs [N, obs_dim]`` (one
environment; a leading batch axis ``[E, N, obs_dim]`` works too) and, for environments whose legal
actions change every step, ``avail`` the env's ``avail_actions(state)``; it returns actions in the
env's format (the Gaussian mean / the most likely legal action). ::

    act, env = pemjax.load_policy("runs/20261221-101500_spread_pem_happo", seed=0)
    obs, state = env.reset(jax.random.PRNGKey(0))
    obs, state, reward, terminated, truncated, info = env.step(key, state, act(obs))

A recurrent run (``recurrent = true``) carries its hidden states: ``act(obs, state=None, avail=None)``
returns ``(actions, state)``; pass ``state=None`` at an episode's first step and the returned state
after that (``act.recurrent`` is True; ``act.initial_state`` is the zero state of one env)::

    h = None
    for t in range(env.max_steps):
        a, h = act(obs, state=h)
        obs, state, *_ = env.step(key, state, a)
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Callable, Optional, Tuple, Union

import jax
import jax.numpy as jnp

from pemjax.config import Config, ConfigError, config_from_dict

#: ``act(obs, avail=None) -> actions``
PolicyFn = Callable[..., jax.Array]


def read_run(run_dir: Union[str, Path], what: str = "load_policy") -> Tuple[Config, Any]:
    """A run directory's config and final exported parameters (``params.msgpack``: every run's
    pytree stacked on a leading axis); one-line errors name the file and the fix."""
    import flax.serialization

    run = Path(run_dir)
    try:
        cfg = config_from_dict(json.loads((run / "config.json").read_text()))
        raw = flax.serialization.msgpack_restore((run / "params.msgpack").read_bytes())
    except FileNotFoundError as e:
        raise ConfigError(f"{what}: {e.filename} is missing; pass a finished run directory written by "
                          f"`pemjax train` (params.msgpack is written at the end of a run)") from None
    except (ValueError, KeyError, TypeError) as e:
        raise ConfigError(f"{what}: {run} holds an unreadable config.json or params.msgpack "
                          f"({str(e).splitlines()[0] if str(e) else type(e).__name__}); re-run training") from None
    return cfg, raw


def load_policy(run_dir: Union[str, Path], seed: int = 0, point: int = 0,
                what: str = "load_policy") -> Tuple[PolicyFn, Any]:
    """``(act, env)`` for seed ``seed`` (0 .. seeds-1, the run's own index) of sweep point ``point``
    (0 for a run without a sweep) of a finished run; ``env`` is the registry environment of the
    run's config (``envs.make(cfg.env, **cfg.env_kwargs)``)."""
    from pemjax.train import Engine

    cfg, raw = read_run(run_dir, what)
    points = len(cfg.sweep_points())
    if not 0 <= seed < cfg.seeds:
        raise ConfigError(f"{what}: seed {seed} is out of range; the run has {cfg.seeds} seed"
                          f"{'s' if cfg.seeds > 1 else ''} (0 .. {cfg.seeds - 1})")
    if not 0 <= point < points:
        raise ConfigError(f"{what}: sweep point {point} is out of range; the run has {points} point"
                          f"{'s' if points > 1 else ''}")
    if "actor" not in raw:
        raise ConfigError(f"{what}: {Path(run_dir) / 'params.msgpack'} has no actor parameters; re-run training")
    engine = Engine(cfg.at_point(cfg.sweep_points()[point]))
    run = point * cfg.seeds + seed
    params = jax.tree_util.tree_map(lambda x: x[run], raw["actor"])
    family = engine.algo

    if getattr(family, "recurrent", False):
        return _recurrent_act(family, params), engine.env.unwrapped

    @jax.jit
    def act(obs, avail: Optional[jax.Array] = None) -> jax.Array:
        single = obs.ndim == 2
        batch = obs[None] if single else obs
        out = family.policy(params, batch, None if avail is None else (avail[None] if single else avail))
        return out[0] if single else out

    return act, engine.env.unwrapped


def _recurrent_act(family, params) -> PolicyFn:
    """A recurrent run's policy: ``act(obs, state=None, avail=None) -> (actions, state)``, ``state``
    the hidden states it returned at the previous step of the same episode (None at an episode's
    first step: zero states)."""
    @jax.jit
    def act(obs, state: Optional[jax.Array] = None, avail: Optional[jax.Array] = None):
        single = obs.ndim == 2
        batch = obs[None] if single else obs
        e = batch.shape[0]
        if state is None:
            h, start = family.policy_state(e), jnp.ones((e,), bool)
        else:
            h, start = (state[None] if single else state), jnp.zeros((e,), bool)
        a, h = family.policy_step(params, h, batch, start, None if avail is None else (avail[None] if single else avail))
        return (a[0], h[0]) if single else (a, h)

    act.recurrent = True
    act.initial_state = family.policy_state(1)[0]   # [N, L, H] zeros: the state at an episode's start
    return act
