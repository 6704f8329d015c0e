"""Host side of a training run: output directory, streaming metrics, progress bar, summary, plot.

The device side is one compiled call (``jax.jit(jax.vmap(train))``); this module only receives
metrics from its callbacks and writes files. All files are written atomically (temp + rename).
"""
from __future__ import annotations

import json
import math
import os
import sys
import threading
import time
from pathlib import Path
from typing import Any, Dict, Optional

import jax
import jax.numpy as jnp
import numpy as np

from pemjax.config import Config
from pemjax.stats import mean_ci95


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


class MetricsSink:
    """Collects per-seed callback rows, writes ``metrics.jsonl`` one line per (iteration, seed) as
    soon as every seed has reported that iteration (and its evaluation, on evaluation iterations),
    and drives the progress bar."""

    def __init__(self, path: Optional[Path], cfg: Config, eval_iterations, progress: bool = True):
        self.cfg = cfg
        self.path = path
        self.file = open(path, "a") if path else None
        self.eval_iterations = set(int(i) for i in eval_iterations)
        self.rows: Dict[int, Dict[int, Dict[str, Any]]] = {}
        self.next_iter = 1
        self.lock = threading.Lock()
        self.start = time.perf_counter()
        self.last_eval: Optional[float] = None
        self.bar = None
        if progress:
            self.open_bar()

    def open_bar(self) -> None:
        from tqdm.auto import tqdm
        cfg = self.cfg
        self.bar = tqdm(total=cfg.num_iterations, unit="it", dynamic_ncols=True, file=sys.stderr,
                        desc=f"{cfg.env}/{cfg.algo} x{cfg.seeds}")

    def __call__(self, kind: str, seed, metrics: Dict[str, Any]) -> None:
        seed = int(np.asarray(seed))
        it = int(np.asarray(metrics["eval_iteration" if kind == "eval" else "iteration"]))
        with self.lock:
            row = self.rows.setdefault(it, {}).setdefault(seed, {})
            row.update({k: _jsonable(v) for k, v in metrics.items()})
            row[f"_{kind}"] = True
            self._flush()

    def _complete(self, it: int) -> bool:
        rows = self.rows.get(it, {})
        if len(rows) < self.cfg.seeds:
            return False
        need_eval = it in self.eval_iterations
        return all(r.get("_iter") and (r.get("_eval") or not need_eval) for r in rows.values())

    def _flush(self) -> None:
        while self._complete(self.next_iter):
            it = self.next_iter
            rows = self.rows.pop(it)
            for seed in sorted(rows):
                r = {k: v for k, v in rows[seed].items() if not k.startswith("_")}
                r["seed"] = seed
                if self.file:
                    self.file.write(json.dumps(r, sort_keys=True) + "\n")
            if self.file:
                self.file.flush()
            evals = [r["eval_return"] for r in rows.values() if r.get("eval_return") is not None]
            if evals:
                self.last_eval = float(np.mean(evals))
            if self.bar is not None:
                rets = [r["train_return"] for r in rows.values() if r.get("train_return") is not None]
                elapsed = max(time.perf_counter() - self.start, 1e-9)
                sps = it * self.cfg.batch_size * self.cfg.seeds / elapsed
                post = {"steps/s": f"{sps:,.0f}"}
                if rets:
                    post["return"] = f"{np.mean(rets):.2f}"
                if self.last_eval is not None:
                    post["eval"] = f"{self.last_eval:.2f}"
                self.bar.set_postfix(post, refresh=False)
                self.bar.update(1)
            self.next_iter += 1

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        if self.file:
            self.file.close()


def eval_iterations(cfg: Config):
    n = cfg.num_iterations
    every = min(cfg.eval_every, n)
    its = list(range(every, n - n % every + 1, every))
    if n % every:
        its.append(n)
    return its


def seed_keys(cfg: Config):
    keys = jax.random.split(jax.random.PRNGKey(cfg.seed), cfg.seeds)
    n_dev = jax.device_count()
    if n_dev > 1 and cfg.seeds % n_dev == 0:
        from jax.sharding import Mesh, NamedSharding, PartitionSpec
        mesh = Mesh(np.array(jax.devices()), ("seed",))
        keys = jax.device_put(keys, NamedSharding(mesh, PartitionSpec("seed")))
    elif n_dev > 1:
        print(f"note: {n_dev} devices but --seeds {cfg.seeds} is not a multiple; running on one device",
              file=sys.stderr)
    return keys


def run_training(cfg: Config, out_root: Optional[Path] = Path("runs"), progress: bool = True,
                 plot: bool = True) -> Dict[str, Any]:
    """Train ``cfg.seeds`` seeds in one compiled call; write the run directory (if ``out_root``)."""
    from pemjax.train import make_train

    # Host callbacks from inside a long CPU computation can hang with the CPU client's async
    # dispatch (jax-ml/jax#25861); one big compiled call gains nothing from it, so turn it off.
    jax.config.update("jax_cpu_enable_async_dispatch", False)
    sink = MetricsSink(None, cfg, eval_iterations(cfg), progress=False)
    train = make_train(cfg, callback=sink)   # builds the env and networks: fails before any file exists
    run_dir = new_run_dir(out_root, cfg) if out_root is not None else None
    if run_dir:
        atomic_write(run_dir / "config.json", cfg.to_json())
        sink.file = open(run_dir / "metrics.jsonl", "a")
    if progress:
        sink.open_bar()
    try:
        keys = seed_keys(cfg)
        seed_ids = jnp.arange(cfg.seeds)
        t0 = time.perf_counter()
        compiled = jax.jit(jax.vmap(train)).lower(keys, seed_ids).compile()
        compile_s = time.perf_counter() - t0
        t1 = time.perf_counter()
        sink.start = t1
        out = jax.block_until_ready(compiled(keys, seed_ids))
        run_s = time.perf_counter() - t1
    finally:
        sink.close()

    ev = jax.tree_util.tree_map(np.asarray, out["eval"])
    final = ev["eval_return"][:, -1]
    total_steps = cfg.num_iterations * cfg.batch_size
    summary = {
        "env": cfg.env, "algo": cfg.algo, "seeds": cfg.seeds, "total_steps": total_steps,
        "final_eval_return_mean": float(np.mean(final)),
        "final_eval_return_std": float(np.std(final)),
        "final_eval_return_ci95": float(mean_ci95(final)[1]),
        "final_eval_return_per_seed": [float(v) for v in final],
        "wall_time_s": compile_s + run_s, "compile_time_s": compile_s, "run_time_s": run_s,
        "steps_per_second": total_steps * cfg.seeds / run_s,
        "devices": jax.device_count(), "platform": jax.default_backend(),
    }
    if "eval_normalized_return" in ev:
        fn = ev["eval_normalized_return"][:, -1]
        summary["final_eval_normalized_return_mean"] = float(np.mean(fn))
        summary["final_eval_normalized_return_std"] = float(np.std(fn))
    if run_dir:
        import flax.serialization
        params = {"actor": out["state"].actor_params, "critic": out["state"].critic_params,
                  "value_norm": out["state"].vnorm}
        atomic_write(run_dir / "params.msgpack", flax.serialization.to_bytes(jax.device_get(params)))
        atomic_write(run_dir / "summary.json", json.dumps(summary, indent=2))
        if plot:
            plot_curve(ev, cfg, run_dir / "curve.png")
    return {"summary": summary, "run_dir": run_dir, "output": out}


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
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    os.replace(tmp, path)
