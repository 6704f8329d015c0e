"""Where the seeds of a run live: the seed axis sharded across the visible devices."""
from __future__ import annotations

import sys

import jax
import numpy as np

from pemjax.config import Config


def seed_sharding(cfg: Config):
    """A ``NamedSharding`` of the seed axis over all devices, or None (one device, or a seed count
    that is not a multiple of the device count)."""
    n_dev = jax.device_count()
    if n_dev > 1 and cfg.seeds % n_dev == 0:
        from jax.sharding import Mesh, NamedSharding, PartitionSpec
        return NamedSharding(Mesh(np.array(jax.devices()), ("seed",)), PartitionSpec("seed"))
    return None


def seed_keys(cfg: Config):
    """The run's per-seed keys ``[seeds, 2]``, placed on the seed sharding when there is one."""
    keys = jax.random.split(jax.random.PRNGKey(cfg.seed), cfg.seeds)
    sharding = seed_sharding(cfg)
    if sharding is not None:
        keys = jax.device_put(keys, sharding)
    elif jax.device_count() > 1:
        print(f"note: {jax.device_count()} devices but --seeds {cfg.seeds} is not a multiple; running on one device",
              file=sys.stderr)
    return keys


def seed_ids(cfg: Config):
    """``arange(seeds)`` on the seed sharding (the chunk function's second argument)."""
    ids = jax.numpy.arange(cfg.seeds)
    sharding = seed_sharding(cfg)
    return ids if sharding is None else jax.device_put(ids, sharding)
