"""Epoch shuffling shared by the actor and critic updates."""
from __future__ import annotations

import jax


def shuffled_minibatches(key, batch, num_minibatch: int):
    """``batch`` (pytree, leading axis = samples) -> the same leaves shaped ``[M, size/M, ...]``,
    rows in a fresh random order (no shuffle needed, or done, for a single minibatch)."""
    size = jax.tree_util.tree_leaves(batch)[0].shape[0]
    m = num_minibatch
    if m == 1:
        return jax.tree_util.tree_map(lambda x: x[None], batch)
    perm = jax.random.permutation(key, size)
    return jax.tree_util.tree_map(lambda x: x[perm].reshape((m, size // m) + x.shape[1:]), batch)
