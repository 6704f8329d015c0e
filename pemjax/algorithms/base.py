"""The protocol an algorithm family implements; the engine (``pemjax.train``) needs nothing else.

A family is one module under ``pemjax/algorithms/`` with a class built as ``Family(cfg, env)``
(``cfg`` the validated ``Config``, ``env`` the training environment the engine made: the registry
env inside auto-reset and episode statistics). It provides, as pure jittable functions of one
seed's pytree state:

- ``init(key) -> state``: everything the family needs (parameters, optimiser states, PEM states,
  replay buffers, environment states, ...). ``state`` must be a ``flax.struct`` dataclass (or any
  pytree with ``.replace``) with two fields the engine reads: ``key`` (a PRNG key; the engine
  splits it for each evaluation and stores one half back) and ``iteration`` (an int32 scalar, the
  number of iterations done).
- ``iteration(state) -> (state, metrics)``: collect experience and learn once; ``iteration``
  advances by 1. ``metrics`` is a dict of arrays (scalars, or per-agent vectors) reduced on device.
- ``policy(params, obs, avail) -> actions``: the deterministic policy for evaluation and
  rendering, on a batch of environments: ``obs [E, N, obs_dim]``, ``avail [E, N, A]`` bools (legal
  actions) or ``None`` for environments without per-step masks; actions in the env's format.
- ``policy_params(state)``: the parameters ``policy`` takes.
- optionally, a policy with a memory (recurrent networks; then ``recurrent`` is True):
  ``policy_state(batch)``, its zero hidden states for ``batch`` environments (None: stateless), and
  ``policy_step(params, h, obs, start, avail) -> (actions, h)``, ``start [E]`` True where ``obs``
  begins an episode. The engine's evaluation and ``load_policy`` use these when present.
- ``export(state) -> dict``: the pytree written to ``params.msgpack`` at the end of a run; its
  ``"actor"`` entry is what ``policy`` takes (``pemjax render`` reads it back).

and two static attributes:

- ``steps_per_iteration``: environment steps per seed one ``iteration`` collects.
- ``guarded``: names of metrics that must stay finite; the NaN guard checks them after every chunk
  (together with the engine's own ``nonfinite_params``, the count of non-finite entries of
  ``export(state)``). Metrics that may legitimately be NaN (``train_return`` when no episode ended)
  are not listed.

and, optionally, ``notes``: a tuple of lines the runner prints at start (what a setting does, e.g.
the on-policy family's effective entropy coefficient under ``entropy_measure = "minibatch_sum"``).

The engine adds ``iteration`` and ``env_steps`` to every iteration's metrics and owns everything
generic: the scans over iterations, evaluation, seed vmapping and sharding, chunking, checkpoints
(the whole ``state``), metrics transfer and the NaN guard. A new family (e.g. an off-policy one with
a replay buffer in its state) adds its module, its class to ``FAMILY_CLASSES`` and its algorithms'
entries to ``SPECS`` in ``pemjax/algorithms/registry.py``, and its config keys; the engine does not
change.
"""
from __future__ import annotations

from typing import Any, Dict, Optional, Protocol, Tuple, runtime_checkable

import jax


@runtime_checkable
class Algorithm(Protocol):
    """``isinstance(obj, Algorithm)`` checks that the members exist (not their signatures)."""

    steps_per_iteration: int
    guarded: Tuple[str, ...]

    def init(self, key: jax.Array) -> Any: ...

    def iteration(self, state: Any) -> Tuple[Any, Dict[str, jax.Array]]: ...

    def policy(self, params: Any, obs: jax.Array, avail: Optional[jax.Array]) -> jax.Array: ...

    def policy_params(self, state: Any) -> Any: ...

    def export(self, state: Any) -> Dict[str, Any]: ...
