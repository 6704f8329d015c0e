"""Weak and strong scaling of one training over several processes on this machine (loopback).

For each process count n in ``--processes``, starts n ``python -m pemjax train --distributed``
processes on 127.0.0.1 (CPU collectives through gloo) that together train ``--seeds`` seeds
(strong scaling; with ``--per-process``, ``--seeds`` seeds per process: weak scaling), n = 1 being
the plain single-process command; waits for them and reads process 0's ``summary.json``. Reported
per n: wall seconds, compile seconds, run seconds (the chunks, each until its metrics from every
process are gathered), env-steps/s over all seeds from the run seconds, and the wall time per env
step relative to one process (1.00 = no overhead). The processes share the machine's cores, so on
one host this measures what distributing costs, not a speed-up; across hosts each process brings
its own cores.

    python benchmarks/bench_distributed.py [--env spread] [--algo happo] [--seeds 4] [--per-process]
        [--steps 5e5] [--processes 1,2] [--out bench_results/bench_distributed.json]

XLA's flags are inherited (``XLA_FLAGS``); the figure depends on them, so they are printed.
"""
from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Dict, List

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pemjax.host.atomic import write_json  # noqa: E402
from pemjax.cli.util import OneLineParser, failer  # noqa: E402

_fail = failer("bench_distributed")


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def measure(env: str, algo: str, seeds: int, steps: int, n: int, extra: List[str] = ()) -> Dict[str, Any]:
    """Train ``seeds`` seeds of ``steps`` env steps each over ``n`` processes; process 0's figures."""
    with tempfile.TemporaryDirectory(prefix="bench_distributed_") as tmp:
        argv = [sys.executable, "-m", "pemjax", "train", "--env", env, "--algo", algo, "--seeds", str(seeds),
                "--steps", str(steps), "--no-progress", "--no-plot", "--set", "checkpoint_every=0",
                "--out", tmp, *extra]
        env_vars = {**os.environ, "JAX_PLATFORMS": "cpu"}
        if n == 1:
            cmds = [argv]
        else:
            port = _port()
            cmds = [argv + ["--distributed", "--coordinator", f"127.0.0.1:{port}", "--num-processes", str(n),
                            "--process-id", str(i)] for i in range(n)]
        t0 = time.perf_counter()
        procs = [subprocess.Popen(c, cwd=ROOT, env=env_vars, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                  text=True) for c in cmds]
        outs = [p.communicate() for p in procs]
        wall = time.perf_counter() - t0
        for p, (_, err) in zip(procs, outs):
            if p.returncode != 0:
                _fail(f"a process of the {n}-process run failed (status {p.returncode}): "
                      f"{err.strip().splitlines()[-1] if err.strip() else 'no output'}")
        (run,) = [d for d in Path(tmp).iterdir() if d.is_dir()]
        s = json.loads((run / "summary.json").read_text())
    return {"processes": n, "seeds": seeds, "wall_s": wall, "compile_s": s["compile_time_s"], "run_s": s["run_time_s"],
            "env_steps_per_s": s["steps_per_second"], "final_eval_return_mean": s["final_eval_return_mean"]}


def table(rows: List[Dict[str, Any]]) -> str:
    base = rows[0]["env_steps_per_s"]
    lines = ["| processes | seeds | wall s | compile s | run s | env-steps/s | time per env step vs 1 process |",
             "|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['processes']} | {r['seeds']} | {r['wall_s']:.1f} | {r['compile_s']:.1f} | {r['run_s']:.1f} | "
                     f"{r['env_steps_per_s']:,.0f} | {base / r['env_steps_per_s']:.2f} |")
    return "\n".join(lines)


def parse_args(argv=None):
    p = OneLineParser(prog="bench_distributed", description=__doc__.splitlines()[0])
    p.add_argument("--env", default="spread", help="environment (default spread)")
    p.add_argument("--algo", default="happo", help="algorithm (default happo)")
    p.add_argument("--seeds", type=int, default=4, help="seeds over all processes (default 4)")
    p.add_argument("--per-process", action="store_true",
                   help="--seeds seeds per process (weak scaling) instead of over all processes")
    p.add_argument("--steps", type=float, default=5e5, help="env steps per seed (default 5e5)")
    p.add_argument("--processes", default="1,2", help="comma-separated process counts (default 1,2)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="config override passed to every run (repeatable)")
    p.add_argument("--out", default=str(ROOT / "bench_results" / "bench_distributed.json"), help="JSON output")
    a = p.parse_args(argv)
    try:
        a.processes = [int(v) for v in a.processes.split(",") if v.strip()]
    except ValueError:
        _fail(f"--processes {a.processes!r} must be comma-separated whole numbers, e.g. 1,2")
    if not a.processes or min(a.processes) < 1:
        _fail("--processes needs process counts >= 1")
    if a.processes[0] != 1:
        a.processes = [1] + [n for n in a.processes if n != 1]   # the baseline comes first
    bad = [] if a.per_process else [n for n in a.processes if a.seeds % n]
    if a.seeds < 1 or bad:
        _fail(f"--seeds {a.seeds} must be a positive multiple of every process count (not of {bad[0]})" if bad
              else f"--seeds {a.seeds} must be positive")
    if not (a.steps >= 1 and float(a.steps).is_integer()):
        _fail(f"--steps {a.steps} must be a whole number of env steps >= 1 (e.g. 5e5)")
    a.steps = int(a.steps)
    return a


def main(argv=None) -> int:
    a = parse_args(argv)
    load = [round(v, 2) for v in os.getloadavg()]
    what = f"{a.seeds} seeds per process" if a.per_process else f"{a.seeds} seeds"
    print(f"# bench_distributed — {a.env}/{a.algo}, {what} x {a.steps:,} steps, processes {a.processes}; "
          f"{os.cpu_count()} CPUs, XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}, load average at start {load}",
          flush=True)
    extra = [f"--set={o}" for o in a.overrides]
    rows = []
    for n in a.processes:
        rows.append(measure(a.env, a.algo, a.seeds * n if a.per_process else a.seeds, a.steps, n, extra))
        r = rows[-1]
        print(f"{n} process{'es' if n > 1 else ''}: {r['env_steps_per_s']:,.0f} env-steps/s "
              f"(run {r['run_s']:.1f} s, compile {r['compile_s']:.1f} s, wall {r['wall_s']:.1f} s)", flush=True)
    end = [round(v, 2) for v in os.getloadavg()]
    print(table(rows))
    print(f"load average at end {end}")
    write_json(Path(a.out), {"env": a.env, "algo": a.algo, "seeds": a.seeds, "per_process": a.per_process,
                             "steps_per_seed": a.steps,
                             "xla_flags": os.environ.get("XLA_FLAGS", ""), "rows": rows,
                             "load_average_start": load, "load_average_end": end})
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
