"""Where the runs of a training live: one run per (sweep point, seed), the run axis sharded across
the visible devices. Run r is sweep point r // seeds and seed r % seeds; every point uses the same
per-seed keys (common random numbers), so a point's seed s equals a separate run of that seed."""
from __future__ import annotations

import sys

import jax
import numpy as np

from pemjax.config import Config


def run_sharding(cfg: Config):
    """A ``NamedSharding`` of the run axis over all devices, or None (one device, or a run count
    that is not a multiple of the device count)."""
    n_dev = jax.device_count()
    if n_dev > 1 and cfg.num_runs % n_dev == 0:
        from jax.sharding import Mesh, NamedSharding, PartitionSpec
        return NamedSharding(Mesh(np.array(jax.devices()), ("run",)), PartitionSpec("run"))
    return None


def seed_keys(cfg: Config):
    """The per-run keys ``[runs, 2]`` (the seeds' keys, repeated for every sweep point), placed on
    the run sharding when there is one."""
    keys = jax.random.split(jax.random.PRNGKey(cfg.seed), cfg.seeds)
    points = cfg.num_runs // cfg.seeds
    if points > 1:
        keys = jax.numpy.tile(keys, (points, 1))
    sharding = run_sharding(cfg)
    if sharding is not None:
        keys = jax.device_put(keys, sharding)
    elif jax.device_count() > 1:
        print(f"note: {jax.device_count()} devices but {cfg.num_runs} runs (seeds x sweep points) is not a "
              f"multiple; running on one device", file=sys.stderr)
    return keys


def run_ids(cfg: Config):
    """``arange(runs)`` on the run sharding (the chunk function's second argument)."""
    ids = jax.numpy.arange(cfg.num_runs)
    sharding = run_sharding(cfg)
    return ids if sharding is None else jax.device_put(ids, sharding)
