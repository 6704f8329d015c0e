"""Host side of a training run: output directory, streaming metrics, progress bar, summary, plot.

The device side is a sequence of compiled chunks over all seeds (``pemjax.train.ChunkedTrain``);
between chunks this module checks for NaN/inf, appends the chunk's metrics and saves a checkpoint.
All files are written atomically (temp + rename): a crash leaves the old or the new file.
"""
from __future__ import annotations

import json
import math
import os
import shutil
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any, Dict, Optional, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from pemjax.checkpoint import CheckpointError
from pemjax.config import Config
from pemjax.stats import mean_ci95


def save_figure(fig, path: Path) -> None:
    """Save a matplotlib figure atomically (temp + rename) and close it."""
    import matplotlib.pyplot as plt
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{path.suffix}")
    fig.savefig(tmp)
    plt.close(fig)
    os.replace(tmp, path)


def atomic_write(path: Path, data: bytes | str) -> None:
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    mode = "wb" if isinstance(data, bytes) else "w"
    with open(tmp, mode) as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _jsonable(x: Any) -> Any:
    x = np.asarray(x)
    if x.ndim == 0:
        v = x.item()
        if isinstance(v, float) and not math.isfinite(v):
            return None
        return v
    return [_jsonable(v) for v in x]


def new_run_dir(root: Path, cfg: Config) -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    base = Path(root) / f"{stamp}_{cfg.env}_{cfg.algo}"
    path, i = base, 1
    while path.exists():
        path, i = base.with_name(f"{base.name}-{i}"), i + 1
    path.mkdir(parents=True)
    return path


class Progress:
    """Progress bar driven by the per-iteration device callbacks (all seeds report an iteration
    before it counts). Only display: results never depend on it."""

    def __init__(self, cfg: Config, initial: int = 0):
        from tqdm.auto import tqdm
        self.cfg = cfg
        self.counts: Dict[int, int] = {}
        self.returns: Dict[int, list] = {}
        self.lock = threading.Lock()
        self.start = time.perf_counter()
        self.initial = initial
        self.last_eval: Optional[float] = None
        self.bar = tqdm(total=cfg.num_iterations, initial=initial, unit="it", dynamic_ncols=True, file=sys.stderr,
                        desc=f"{cfg.env}/{cfg.algo} x{cfg.seeds}")

    def __call__(self, kind: str, seed, metrics: Dict[str, Any]) -> None:
        if kind != "iter":
            return
        it = int(np.asarray(metrics["iteration"]))
        ret = float(np.asarray(metrics["train_return"]))
        with self.lock:
            self.counts[it] = self.counts.get(it, 0) + 1
            if math.isfinite(ret):
                self.returns.setdefault(it, []).append(ret)
            if self.counts[it] < self.cfg.seeds:
                return
            del self.counts[it]
            rets = self.returns.pop(it, [])
            elapsed = max(time.perf_counter() - self.start, 1e-9)
            post = {"steps/s": f"{(it - self.initial) * self.cfg.batch_size * self.cfg.seeds / elapsed:,.0f}"}
            if rets:
                post["return"] = f"{np.mean(rets):.2f}"
            if self.last_eval is not None:
                post["eval"] = f"{self.last_eval:.2f}"
            self.bar.set_postfix(post, refresh=False)
            self.bar.update(1)

    def close(self) -> None:
        self.bar.close()


class NonFiniteError(RuntimeError):
    """Training produced a NaN/inf loss, gradient or parameter; the message names where."""


#: per-iteration metrics the NaN guard checks, in the order they are reported (losses, gradients, parameters)
GUARDED = ("actor_objective", "critic_loss", "entropy", "pem_term", "actor_grad_norm", "critic_grad_norm",
           "nonfinite_params")


def find_nonfinite(met: Dict[str, np.ndarray]) -> Optional[Tuple[int, int, str]]:
    """The first (iteration, seed, quantity) whose loss, gradient norm or parameters are not finite."""
    first = None
    for name in GUARDED:
        if name not in met:
            continue
        v = np.asarray(met[name])
        bad = (v != 0) if name == "nonfinite_params" else ~np.isfinite(v)
        bad = bad.reshape(bad.shape[0], bad.shape[1], -1).any(axis=-1)   # [seeds, iters]
        if bad.any():
            seeds, cols = np.nonzero(bad)
            j = int(cols.min())
            s = int(seeds[cols == j].min())
            it = int(np.asarray(met["iteration"])[s, j])
            if first is None or it < first[0]:
                first = (it, s, "parameters" if name == "nonfinite_params" else name)
    return first


class MetricsLog:
    """``metrics.jsonl``: one line per (iteration, seed), evaluation results merged into the lines of
    evaluation iterations. Rewritten atomically after every chunk (copy + append + rename), so a
    crash leaves the previous or the new file, never a torn one. On resume it is cut back to the
    checkpoint's iteration (a crash after a chunk's metrics but before its checkpoint)."""

    def __init__(self, path: Optional[Path], cfg: Config, start: int = 0):
        self.path, self.cfg = path, cfg
        self.evals: Dict[int, Dict[int, Dict[str, Any]]] = {}    # iteration -> seed -> eval row
        if path is None or not path.exists():
            if start and path is not None:
                raise CheckpointError(f"{path} is missing but the checkpoint is at iteration {start}; "
                                      f"cannot resume without the metrics of iterations 1..{start}")
            if path is not None:
                atomic_write(path, "")
            return
        kept, seen = [], set()
        for n, line in enumerate(path.read_text().splitlines(), 1):
            try:
                row = json.loads(line)
                key = (int(row["iteration"]), int(row["seed"]))
            except (ValueError, KeyError, TypeError):
                raise CheckpointError(f"{path} line {n} is unreadable; the run directory is damaged") from None
            if key[0] > start:
                continue   # written after the checkpoint we resume from: that chunk runs again
            if key in seen:
                raise CheckpointError(f"{path} has iteration {key[0]} seed {key[1]} twice; the run directory is damaged")
            seen.add(key)
            kept.append(line)
            if "eval_return" in row:
                self.evals.setdefault(key[0], {})[key[1]] = {k: v for k, v in row.items() if _is_eval_key(k)}
        expected = {(i, s) for i in range(1, start + 1) for s in range(cfg.seeds)}
        if seen != expected:
            missing = sorted(expected - seen)[:1]
            raise CheckpointError(f"{path} does not hold every (iteration, seed) up to the checkpoint's iteration "
                                  f"{start} (first missing: {missing}); the run directory is damaged")
        atomic_write(path, "".join(line + "\n" for line in kept))

    def append(self, met: Dict[str, np.ndarray], ev: Dict[str, np.ndarray]) -> None:
        its = np.asarray(met["iteration"])            # [seeds, iters]
        ev_its = np.asarray(ev["eval_iteration"])     # [seeds, evals]
        lines = []
        for j in range(its.shape[1]):
            for s in range(its.shape[0]):
                row = {k: _jsonable(v[s, j]) for k, v in met.items()}
                it = int(its[s, j])
                hit = np.nonzero(ev_its[s] == it)[0]
                if hit.size:
                    erow = {k: _jsonable(v[s, hit[0]]) for k, v in ev.items()}
                    row.update(erow)
                    self.evals.setdefault(it, {})[s] = erow
                row["seed"] = s
                lines.append(json.dumps(row, sort_keys=True) + "\n")
        if self.path is None:
            return
        tmp = self.path.with_name(f".{self.path.name}.tmp{os.getpid()}")
        shutil.copyfile(self.path, tmp)
        with open(tmp, "a") as f:
            f.writelines(lines)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.path)

    def eval_arrays(self) -> Dict[str, np.ndarray]:
        """Every evaluation so far as ``[seeds, evals]`` arrays (eval_return, env_steps, ...)."""
        its = sorted(self.evals)
        keys = self.evals[its[0]][0].keys() if its else ()
        out = {k: np.array([[_num(self.evals[i][s].get(k)) for i in its] for s in range(self.cfg.seeds)])
               for k in keys}
        return out


def _is_eval_key(k: str) -> bool:
    return k.startswith("eval_") or k == "env_steps"


def _num(v):
    return np.nan if v is None else v


def _seed_sharding(cfg: Config):
    n_dev = jax.device_count()
    if n_dev > 1 and cfg.seeds % n_dev == 0:
        from jax.sharding import Mesh, NamedSharding, PartitionSpec
        return NamedSharding(Mesh(np.array(jax.devices()), ("seed",)), PartitionSpec("seed"))
    return None


def seed_keys(cfg: Config):
    keys = jax.random.split(jax.random.PRNGKey(cfg.seed), cfg.seeds)
    sharding = _seed_sharding(cfg)
    if sharding is not None:
        keys = jax.device_put(keys, sharding)
    elif jax.device_count() > 1:
        print(f"note: {jax.device_count()} devices but --seeds {cfg.seeds} is not a multiple; running on one device",
              file=sys.stderr)
    return keys


def _kill_hook(point: str, chunk: int) -> None:
    """Test hook: ``PEMJAX_TEST_KILL=<point>:<chunk>`` SIGKILLs this process at that point
    (``metrics`` = after chunk's metrics are written, before its checkpoint; ``checkpoint`` = after
    its checkpoint). Used by the resume tests to die at the worst moments."""
    spec = os.environ.get("PEMJAX_TEST_KILL")
    if spec and spec == f"{point}:{chunk}":
        os.kill(os.getpid(), signal.SIGKILL)


def run_training(cfg: Config, out_root: Optional[Path] = Path("runs"), progress: bool = True,
                 plot: bool = True, resume: Optional[Path] = None) -> Dict[str, Any]:
    """Train ``cfg.seeds`` seeds at once, chunk by chunk (``cfg.chunk_iterations``), writing the run
    directory (if ``out_root`` or ``resume``) and a checkpoint after every chunk.

    ``resume``: an existing run directory to continue from its newest valid checkpoint (``cfg``
    must be that run's config; the CLI checks). Raises ``NonFiniteError`` when a loss, gradient or
    parameter stops being finite (nothing of that chunk is saved) and ``CheckpointError`` for a
    damaged run directory."""
    from pemjax import checkpoint as ckpt
    from pemjax.train import ChunkedTrain, chunk_plan

    # Host callbacks from inside a long CPU computation can hang with the CPU client's async
    # dispatch (jax-ml/jax#25861); chunks are long compiled calls, so turn it off.
    jax.config.update("jax_cpu_enable_async_dispatch", False)
    t_start = time.perf_counter()
    run_dir = Path(resume) if resume is not None else None
    ckpt_dir = run_dir / "checkpoints" if run_dir else None
    start = 0
    if run_dir is not None:
        start = ckpt.latest(ckpt_dir) or 0
        if start:
            ckpt.verify(ckpt_dir, start)   # before anything is rewritten
    bar: Optional[Progress] = None   # opened once the run directory exists; the callback reads it then
    callback = (lambda kind, seed, m: bar(kind, seed, m)) if progress else None
    chunked = ChunkedTrain(cfg, callback=callback)   # builds env + networks: fails before any file exists
    if run_dir is None and out_root is not None:
        run_dir = new_run_dir(out_root, cfg)
        ckpt_dir = run_dir / "checkpoints"
        atomic_write(run_dir / "config.json", cfg.to_json())
    checkpointing = run_dir is not None and cfg.chunk_iterations > 0

    keys = seed_keys(cfg)
    sharding = _seed_sharding(cfg)
    seed_ids = jnp.arange(cfg.seeds) if sharding is None else jax.device_put(jnp.arange(cfg.seeds), sharding)
    meta: Dict[str, Any] = {"run_time_s": 0.0, "compile_time_s": 0.0}
    if start:
        target = ckpt.abstract_like(jax.eval_shape(chunked.init, keys), sharding)
        ts, meta = ckpt.restore(ckpt_dir, start, target)
        if int(np.asarray(ts.iteration)[0]) != start:
            raise ckpt.CheckpointError(f"checkpoint {ckpt_dir / str(start)} holds iteration "
                                       f"{int(np.asarray(ts.iteration)[0])}, not {start}; the run directory is damaged")
    else:
        ts = chunked.init(keys)
    log = MetricsLog(run_dir / "metrics.jsonl" if run_dir else None, cfg, start)
    if progress:
        bar = Progress(cfg, initial=start)
        if log.evals:
            bar.last_eval = float(np.mean([r["eval_return"] for r in log.evals[max(log.evals)].values()]))
    plan = chunk_plan(cfg, start)
    run_s, n_done, mets = 0.0, 0, []
    try:
        for c, (n_blocks, rem) in enumerate(plan):
            fn = chunked.compiled(ts, seed_ids, n_blocks, rem)   # compiles once per chunk shape
            t0 = time.perf_counter()
            ts, met, ev = jax.block_until_ready(fn(ts, seed_ids))
            run_s += time.perf_counter() - t0
            met, ev = jax.device_get((met, ev))
            bad = find_nonfinite(met)
            if bad is not None:
                it, seed, what = bad
                good = ckpt.latest(ckpt_dir) if checkpointing else None
                where = (f"the last good checkpoint {ckpt_dir / str(good)} (iteration {good}) is intact"
                         if good else "no checkpoint was saved before it")
                raise NonFiniteError(f"non-finite {what} at iteration {it}, seed {seed}: training stopped and "
                                     f"nothing after iteration {good or 0} was saved; {where}; fix the config "
                                     f"(e.g. lower actor_lr/critic_lr) and start a new run")
            log.append(met, ev)
            mets.append(met)
            n_done += int(np.asarray(met["iteration"]).shape[1])
            if bar is not None and "eval_return" in ev:
                bar.last_eval = float(np.mean(np.asarray(ev["eval_return"])[:, -1]))
            _kill_hook("metrics", c + 1)
            if checkpointing:
                it_now = int(np.asarray(ts.iteration)[0])
                ckpt.save(ckpt_dir, it_now, ts, {"run_time_s": float(meta["run_time_s"]) + run_s,
                                                 "compile_time_s": float(meta["compile_time_s"]) +
                                                 chunked.compile_time_s})
                _kill_hook("checkpoint", c + 1)
    finally:
        if bar is not None:
            bar.close()

    compile_s = chunked.compile_time_s
    ev = log.eval_arrays()
    final = ev["eval_return"][:, -1]
    total_steps = cfg.num_iterations * cfg.batch_size
    summary = {
        "env": cfg.env, "algo": cfg.algo, "seeds": cfg.seeds, "total_steps": total_steps,
        "final_eval_return_mean": float(np.mean(final)),
        "final_eval_return_std": float(np.std(final)),
        "final_eval_return_ci95": float(mean_ci95(final)[1]),
        "final_eval_return_per_seed": [float(v) for v in final],
        "wall_time_s": time.perf_counter() - t_start, "compile_time_s": compile_s, "run_time_s": run_s,
        # None when a resumed run had nothing left to do
        "steps_per_second": n_done * cfg.batch_size * cfg.seeds / run_s if run_s > 0 else None,
        "resumed_from_iteration": start, "chunks": len(plan),
        "devices": jax.device_count(), "platform": jax.default_backend(),
    }
    if "eval_normalized_return" in ev:
        fn = ev["eval_normalized_return"][:, -1]
        summary["final_eval_normalized_return_mean"] = float(np.mean(fn))
        summary["final_eval_normalized_return_std"] = float(np.std(fn))
    if run_dir:
        import flax.serialization
        params = {"actor": ts.actor_params, "critic": ts.critic_params, "value_norm": ts.vnorm}
        atomic_write(run_dir / "params.msgpack", flax.serialization.to_bytes(jax.device_get(params)))
        atomic_write(run_dir / "summary.json", json.dumps(summary, indent=2))
        if plot:
            plot_curve(ev, cfg, run_dir / "curve.png")
    metrics = (jax.tree_util.tree_map(lambda *xs: np.concatenate(xs, axis=1), *mets) if mets else {})
    return {"summary": summary, "run_dir": run_dir, "output": {"state": ts, "metrics": metrics, "eval": ev}}


def plot_curve(ev: Dict[str, np.ndarray], cfg: Config, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = ev["env_steps"][0]
    mean, ci = mean_ci95(ev["eval_return"], axis=0)
    fig, ax = plt.subplots(figsize=(6, 4), dpi=110)
    for i, curve in enumerate(ev["eval_return"]):
        ax.plot(x, curve, lw=0.8, alpha=0.35, color="C0", label="seeds" if i == 0 else None)
    ax.plot(x, mean, lw=2, color="C0", label=f"{cfg.algo} (mean of {cfg.seeds} seeds)")
    ax.fill_between(x, mean - ci, mean + ci, alpha=0.25, label="95% CI")
    ax.set_xlabel("environment steps per seed")
    ax.set_ylabel("eval team return")
    ax.set_title(f"{cfg.env} — {cfg.algo}")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    fig.tight_layout()
    save_figure(fig, path)
