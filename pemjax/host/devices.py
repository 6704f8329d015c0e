"""Where the runs of a training live: one run per (sweep point, seed), the run axis sharded across
the devices (of every process, in a distributed run: ``pemjax.host.distributed``). Run r is sweep point
r // seeds and seed r % seeds; every point uses the same per-seed keys (common random numbers), so
a point's seed s equals a separate run of that seed."""
from __future__ import annotations

import sys
from pathlib import Path
from typing import Optional

import jax
import numpy as np

from pemjax.config import Config, ConfigError


def run_sharding(cfg: Config):
    """A ``NamedSharding`` of the run axis over all devices, or None (one device, or a run count
    that is not a multiple of the device count in a single process). In a distributed run the runs
    must divide evenly over the devices of all processes: otherwise a one-line ``ConfigError``."""
    n_dev = jax.device_count()
    if n_dev > 1 and cfg.num_runs % n_dev == 0:
        from jax.sharding import Mesh, NamedSharding, PartitionSpec
        return NamedSharding(Mesh(np.array(jax.devices()), ("run",)), PartitionSpec("run"))
    if jax.process_count() > 1:
        raise ConfigError(f"config: {cfg.num_runs} runs (seeds x sweep points) do not divide over the {n_dev} "
                          f"devices of {jax.process_count()} processes; make seeds x sweep points a multiple of {n_dev}")
    return None


def put_on(values, sharding):
    """Host or local ``values`` (equal on every process) placed on ``sharding``: ``device_put`` in
    one process, each process's own slices of a global array in a distributed run."""
    if jax.process_count() > 1:
        from pemjax.host.distributed import to_global
        return to_global(jax.device_get(values), sharding)
    return jax.device_put(values, sharding)


def _place(cfg: Config, values):
    """``values`` on the run sharding, when there is one."""
    sharding = run_sharding(cfg)
    return values if sharding is None else put_on(values, sharding)


def seed_keys(cfg: Config):
    """The per-run keys ``[runs, 2]`` (the seeds' keys, repeated for every sweep point), placed on
    the run sharding when there is one. Seed i's key is ``split(PRNGKey(cfg.seed), n)[i]``, the
    same for every n > i (JAX's partitionable threefry), so seeds ``seed_offset ..`` trained in one
    call are those seeds of a larger call."""
    if cfg.seed_offset and not jax.config.jax_threefry_partitionable:
        raise ConfigError("config: seed_offset needs jax_threefry_partitionable (the default from JAX 0.5): without it "
                         "a seed's key depends on how many seeds are split; set it or use seed_offset=0")
    keys = jax.random.split(jax.random.PRNGKey(cfg.seed), cfg.seed_offset + cfg.seeds)[cfg.seed_offset:]
    points = cfg.num_runs // cfg.seeds
    if points > 1:
        keys = jax.numpy.tile(keys, (points, 1))
    if run_sharding(cfg) is None and jax.device_count() > 1:
        print(f"note: {jax.device_count()} devices but {cfg.num_runs} runs (seeds x sweep points) is not a "
              f"multiple; running on one device", file=sys.stderr)
    return _place(cfg, keys)


def run_ids(cfg: Config):
    """``arange(runs)`` on the run sharding (the chunk function's second argument)."""
    return _place(cfg, jax.numpy.arange(cfg.num_runs))


def available_memory() -> Optional[int]:
    """Bytes of memory available now (Linux ``MemAvailable``), or None where unknown."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def check_memory(cfg: Config, state_shapes, processes: int = 1) -> None:
    """Print the training state's size when it is large (replay buffers) and refuse, with the
    figure, a run whose state alone would not fit in the memory available (this process's share
    of the runs, in a distributed run of ``processes``)."""
    total = sum(int(np.prod(x.shape)) * x.dtype.itemsize for x in jax.tree_util.tree_leaves(state_shapes))
    per_run = total / cfg.num_runs
    runs = cfg.num_runs // processes
    here = f"{runs} runs" if processes == 1 else f"this process's {runs} runs"
    total = per_run * runs
    if total > 256 * 2 ** 20:
        print(f"training state: {per_run / 2 ** 20:,.0f} MiB per run, {total / 2 ** 30:.2f} GiB for "
              f"{here} (replay buffers included)", file=sys.stderr)
    available = available_memory()
    if available is not None and total > 0.9 * available:
        raise ConfigError(f"config: the training state needs {total / 2 ** 30:.2f} GiB ({per_run / 2 ** 20:,.0f} MiB "
                          f"per run x {here}) but {available / 2 ** 30:.2f} GiB are available; lower "
                          f"buffer_size, seeds or num_envs")

