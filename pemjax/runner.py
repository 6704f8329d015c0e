"""The host loop of a training run: chunks of the engine, and after each one the small pieces
that look at it (NaN guard, metrics log, progress bar, checkpoint); then summary, parameters and
curve. Every file is written atomically (``pemjax.atomic``). The runs are the config's seeds, times
its sweep points (``pemjax.devices``). In a distributed run (``pemjax.distributed``) every process
runs this loop on its share of the runs; each chunk's metrics are gathered to all of them, and
process 0 alone writes the run directory (checkpoints: every process its shards)."""
from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any, Callable, Dict, Optional, Sequence

import jax
import numpy as np

from pemjax import checkpoint as ckpt
from pemjax import distributed as dist
from pemjax import guard, report
from pemjax.atomic import atomic_write
from pemjax.config import Config, ConfigError
from pemjax.devices import run_ids, run_sharding, seed_keys
from pemjax.guard import NonFiniteError
from pemjax.metrics_log import MetricsLog
from pemjax.progress import Progress
from pemjax.train import CompiledChunks, Engine, Step, chunk_plan

__all__ = ["NonFiniteError", "new_run_dir", "run_training"]

#: ``event(name, chunk)`` with name "metrics" (the chunk's metrics are in metrics.jsonl) or
#: "checkpoint" (its checkpoint is saved); chunks count from 1 in each process
Event = Callable[[str, int], None]


def new_run_dir(root: Path, cfg: Config) -> Path:
    """A fresh ``root/<time>_<env>_<algo>[-k]/``."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    base = Path(root) / f"{stamp}_{cfg.env}_{cfg.algo}"
    path, i = base, 1
    while path.exists():
        path, i = base.with_name(f"{base.name}-{i}"), i + 1
    path.mkdir(parents=True)
    return path


def _available_memory() -> Optional[int]:
    """Bytes of memory available now (Linux ``MemAvailable``), or None where unknown."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def check_memory(cfg: Config, state_shapes) -> None:
    """Print the training state's size when it is large (replay buffers) and refuse, with the
    figure, a run whose state alone would not fit in the memory available (this process's share
    of the runs, in a distributed run)."""
    total = sum(int(np.prod(x.shape)) * x.dtype.itemsize for x in jax.tree_util.tree_leaves(state_shapes))
    per_run = total / cfg.num_runs
    runs = cfg.num_runs // dist.processes()
    here = f"{runs} runs" if dist.processes() == 1 else f"this process's {runs} runs"
    total = per_run * runs
    if total > 256 * 2 ** 20:
        print(f"training state: {per_run / 2 ** 20:,.0f} MiB per run, {total / 2 ** 30:.2f} GiB for "
              f"{here} (replay buffers included)", file=sys.stderr)
    available = _available_memory()
    if available is not None and total > 0.9 * available:
        raise ConfigError(f"config: the training state needs {total / 2 ** 30:.2f} GiB ({per_run / 2 ** 20:,.0f} MiB "
                          f"per run x {here}) but {available / 2 ** 30:.2f} GiB are available; lower "
                          f"buffer_size, seeds or num_envs")


def _restore(chunks: CompiledChunks, ckpt_dir: Path, start: int, keys, cfg: Config):
    """The stacked state of checkpoint ``start`` and its meta, onto the run's seed sharding."""
    target = ckpt.abstract_like(jax.eval_shape(chunks.init, keys), run_sharding(cfg))
    state, meta = ckpt.restore(ckpt_dir, start, target)
    held = int(dist.local_first(state.iteration))
    if held != start:
        raise ckpt.CheckpointError(f"checkpoint {ckpt_dir / str(start)} holds iteration {held}, not {start}; "
                                   f"the run directory is damaged")
    return state, meta


def run_training(cfg: Config, out_root: Optional[Path] = Path("runs"), progress: bool = True,
                 plot: bool = True, resume: Optional[Path] = None, events: Sequence[Event] = (),
                 wrap_step: Optional[Callable[[Step], Step]] = None,
                 family: Optional[Callable] = None, loggers: Sequence[Callable] = ()) -> Dict[str, Any]:
    """Train all runs (``cfg.seeds`` seeds x the sweep points) at once, chunk by chunk
    (``cfg.chunk_iterations``), writing the run
    directory (under ``out_root``, or ``resume``) and a checkpoint after every chunk.

    ``resume``: an existing run directory to continue from its newest valid checkpoint (``cfg``
    must be that run's config; the CLI checks). ``events``: functions called after each chunk's
    metrics are written and after its checkpoint is saved (see ``Event``). ``wrap_step`` and
    ``family``: passed to ``Engine``. ``loggers``: factories ``make(run_dir, cfg, start_env_steps)``
    of dashboards (``pemjax.loggers``) fed every chunk's metrics after ``metrics.jsonl``. Raises ``NonFiniteError`` when a loss, gradient or parameter stops being finite
    (nothing of that chunk is saved) and ``CheckpointError`` for a damaged run directory.

    Returns ``{"summary", "run_dir", "output": {"state", "metrics", "eval"}}``."""
    # Host callbacks from inside a long CPU computation can hang with the CPU client's async
    # dispatch (jax-ml/jax#25861); chunks are long compiled calls, so turn it off.
    jax.config.update("jax_cpu_enable_async_dispatch", False)
    t_start = time.perf_counter()
    main = dist.is_main()   # in a distributed run only process 0 writes files, shows progress, logs
    run_dir = Path(resume) if resume is not None else None
    start = (ckpt.latest(run_dir / "checkpoints") or 0) if run_dir else 0
    with dist.collective("start-up"):
        start = dist.broadcast_int(start)   # process 0's view of the run directory decides
    if start:
        ckpt.verify(run_dir / "checkpoints", start)   # before anything is rewritten
        wrote = ckpt.processes_of(run_dir / "checkpoints", start)
        if wrote != dist.processes():
            raise ConfigError(f"resume: checkpoint {start} of {run_dir} was written by {wrote} process"
                              f"{'es' if wrote > 1 else ''} but this run has {dist.processes()}; resume it with "
                              f"{wrote} process{'es' if wrote > 1 else ''}")
    bar: Optional[Progress] = None   # opened once the run directory exists; the callback reads it then
    # a distributed run's chunks carry no per-iteration callback (under a sharded jit it would run on
    # device 0, moving every run's metrics there each iteration): its bar advances once per chunk
    distributed = dist.processes() > 1
    engine = Engine(cfg, callback=(lambda *a: bar(*a)) if progress and not distributed else None,
                    wrap_step=wrap_step, family=family)
    chunks = CompiledChunks(engine, run_sharding(cfg))   # env, networks, validation: fails before any file
    check_memory(cfg, jax.eval_shape(chunks.init, seed_keys(cfg)))
    if main:
        for line in getattr(engine.algo, "notes", ()):   # e.g. what entropy_measure does to the bonus
            print(line, file=sys.stderr)
    if run_dir is None and out_root is not None:
        run_dir = new_run_dir(out_root, cfg) if main else None
        if distributed:   # process 0's name for it, absolute: the other processes may start elsewhere
            with dist.collective("start-up"):
                run_dir = Path(dist.broadcast_text(str(run_dir.absolute()) if main else ""))
        if main:
            atomic_write(run_dir / "config.json", cfg.to_json())
    ckpt_dir = run_dir / "checkpoints" if run_dir else None
    checkpointing = run_dir is not None and cfg.chunk_iterations > 0

    keys, ids = seed_keys(cfg), run_ids(cfg)
    state, meta = _restore(chunks, ckpt_dir, start, keys, cfg) if start else (chunks.init(keys), {})
    log_path = run_dir / "metrics.jsonl" if run_dir else None
    if main:   # on resume process 0 cuts the file back to the checkpoint; the others read it afterwards
        log = MetricsLog(log_path, cfg.seeds, start, len(cfg.sweep_points()))
    with dist.collective("start-up", run_dir):
        dist.barrier("metrics log")
    if not main:
        log = MetricsLog(log_path, cfg.seeds, start, len(cfg.sweep_points()), write=False)
    dashboards = ([make(run_dir, cfg, start * engine.algo.steps_per_iteration) for make in loggers]
                  if run_dir and main else [])
    if progress and main:
        bar = Progress(cfg, engine.algo.steps_per_iteration, initial=start)
        bar.last_eval = log.last_eval_return
    plan = chunk_plan(cfg, start)
    run_s, n_done, mets = 0.0, 0, []
    try:
        for c, (n_blocks, rem) in enumerate(plan, 1):
            fn = chunks.compiled(state, ids, n_blocks, rem)   # compiles once per chunk shape
            t0 = time.perf_counter()
            state, met, ev = jax.block_until_ready(fn(state, ids))
            if distributed:
                with dist.collective(f"the metrics up to iteration {int(dist.local_first(state.iteration))}", run_dir):
                    met, ev = dist.gather((met, ev))
                run_s += time.perf_counter() - t0   # the chunk is done once every process's metrics are here
            else:
                run_s += time.perf_counter() - t0
                met, ev = jax.device_get((met, ev))
            guard.check(met, engine.algo.guarded, ckpt.latest(ckpt_dir) if checkpointing else None, ckpt_dir,
                        log.describe)
            log.append(met, ev)
            for dashboard in dashboards:
                dashboard.log_chunk(met, ev)
            mets.append(met)
            n_done += int(np.asarray(met["iteration"]).shape[1])
            if bar is not None:
                bar.last_eval = log.last_eval_return
                if distributed:
                    bar.chunk(met)
            for event in events:
                event("metrics", c)
            if checkpointing:
                it = int(dist.local_first(state.iteration))
                with dist.collective(f"checkpoint {it}", run_dir):
                    ckpt.save(ckpt_dir, it, state,
                              {"run_time_s": meta.get("run_time_s", 0.0) + run_s,
                               "compile_time_s": meta.get("compile_time_s", 0.0) + chunks.compile_time_s})
                for event in events:
                    event("checkpoint", c)
    finally:
        if bar is not None:
            bar.close()
        for dashboard in dashboards:
            dashboard.close()

    ev = log.eval_arrays()
    steps = engine.algo.steps_per_iteration
    summary = report.summary(
        cfg, ev, steps, wall_time_s=time.perf_counter() - t_start, compile_time_s=chunks.compile_time_s,
        run_time_s=run_s,
        # None when a resumed run had nothing left to do
        steps_per_second=n_done * steps * cfg.num_runs / run_s if run_s > 0 else None,
        resumed_from_iteration=start, chunks=len(plan), devices=jax.device_count(), processes=dist.processes(),
        platform=jax.default_backend())
    if run_dir:
        import json

        import flax.serialization
        with dist.collective("the final parameters", run_dir):
            params = dist.gather(jax.vmap(engine.algo.export)(state))
        if main:
            atomic_write(run_dir / "params.msgpack", flax.serialization.to_bytes(params))
            atomic_write(run_dir / "summary.json", json.dumps(summary, indent=2))
            if plot:
                report.plot_curve(ev, cfg, run_dir / "curve.png")
    metrics = jax.tree_util.tree_map(lambda *xs: np.concatenate(xs, axis=1), *mets) if mets else {}
    return {"summary": summary, "run_dir": run_dir, "output": {"state": state, "metrics": metrics, "eval": ev}}
