"""Where one compiled training call spends its time, op by op, from a ``jax.profiler`` trace.

One steady-state call of ``--iterations`` iterations (all seeds vmapped, as in training; the call
ends with one deterministic evaluation) runs under ``jax.profiler.trace``. The trace holds one event
per XLA CPU thunk (an op of the compiled program: a fusion, a dot, a loop); the time of every op
that is not a loop or branch (whose events span their bodies' ops) is attributed to
the phase its op belongs to, read from the op's ``op_name`` metadata in the compiled HLO (or, where
XLA dropped it, from the loop the op runs in), where the engine's named scopes put it:

- on-policy: ``rollout`` (policy and critic forward passes, the env), ``gae`` (value
  denormalisation, the bootstrap value, GAE), ``actor_update`` (advantage normalisation, every
  agent's epochs and minibatches, PEM), ``critic_update``;
- off-policy: ``collect`` (exploring env steps into the buffer), ``sample`` (replay batches),
  ``critic_update`` / ``actor_update`` (TD3's; MASAC and Q-learning updates count as ``updates``);
- ``evaluate`` (the deterministic evaluation), and ``other`` (the call's start: network init, env
  reset, the off-policy buffer's zeroing; loop control, counters, metrics).

Printed: the call's wall time traced and untraced (the profiler's overhead apart); per phase the summed op time, its share, and the same per env step;
the ops with the largest own time. With two threads XLA can run independent ops at once, so the
summed op time may exceed the wall time; ``outside ops`` is the wall time not covered by any op
(dispatch, host callbacks, idle threads).

    python benchmarks/profile_trace.py [--config harl-mpe|jaxmarl-ippo-ff|harl-mpe-offpolicy]
        [--algo pem_happo] [--seeds 1] [--iterations 5] [--top 12] [--out JSON] [--set KEY=VALUE ...]

XLA flags as ``benchmarks/bench_train.py`` sets them (single-threaded Eigen unless
``--eigen-threads``).
"""
from __future__ import annotations

import collections
import gzip
import json
import os
import re
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Dict, List, Tuple

if __name__ == "__main__" and "--eigen-threads" not in sys.argv and "xla_cpu_multi_thread_eigen" not in \
        os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_multi_thread_eigen=false").strip()

import bench_train as B  # noqa: E402  (benchmarks/ is the script's directory)
from pemjax.cli.util import OneLineParser, failer  # noqa: E402
from pemjax.config import ConfigError, nest, parse_override  # noqa: E402

fail = failer("profile_trace")

#: the engine's named scopes, innermost first: an op belongs to the first one on its op_name path
PHASES = ("evaluate", "sample", "critic_update", "actor_update", "updates", "collect", "gae", "rollout")
_INSTR = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=\s*(.*)$")
_COMP = re.compile(r"^(?:ENTRY\s+)?%?([\w.\-]+)\s.*\{\s*$")
_CALLS = re.compile(r"\b(?:body|condition|calls|to_apply)=%?([\w.\-]+)")
_BRANCHES = re.compile(r"branch_computations=\{([^}]*)\}")
_OP_NAME = re.compile(r"metadata=\{[^}]*op_name=\"([^\"]*)\"")
_CONTAINER = re.compile(r"\s(?:while|conditional|call)\(")


def hlo_ops(hlo_text: str) -> Tuple[Dict[str, str], set]:
    """From the optimised HLO: ``{instruction: phase}`` and the set of container instructions
    (``while`` / ``conditional`` / ``call``, whose thunks time their bodies' thunks). An instruction's
    phase is the one its ``op_name`` metadata names, else that of the instruction whose computation
    it is in (XLA's passes drop ``op_name`` from some ops they create: those inside the actor's epoch
    loop count as the actor update's)."""
    own: Dict[str, str] = {}
    comp_of: Dict[str, str] = {}
    caller: Dict[str, str] = {}      # computation -> the instruction that calls it
    containers = set()
    comp = None
    for line in hlo_text.splitlines():
        if line and not line[0].isspace():
            m = _COMP.match(line)
            comp = m.group(1) if m else None
            continue
        m = _INSTR.match(line)
        if not m or comp is None:
            continue
        name, rest = m.groups()
        comp_of[name] = comp
        meta = _OP_NAME.search(rest)
        own[name] = phase_of(meta.group(1)) if meta else "other"
        for c in _CALLS.findall(rest):
            caller.setdefault(c, name)
        for group in _BRANCHES.findall(rest):
            for c in group.split(","):
                caller.setdefault(c.strip().lstrip("%"), name)
        if _CONTAINER.search(rest):
            containers.add(name)

    def phase(name: str, depth: int = 0) -> str:
        ph = own.get(name, "other")
        up = caller.get(comp_of.get(name, ""))
        return ph if ph != "other" or up is None or depth > 64 else phase(up, depth + 1)

    return {name: phase(name) for name in own}, containers


def phase_of(op_name: str) -> str:
    parts = set(re.split(r"[/()]", op_name))
    return next((p for p in PHASES if p in parts), "other")


def covered_us(events: List[Dict[str, Any]]) -> float:
    """Microseconds of the timeline covered by at least one thunk (any thread)."""
    spans = sorted((e["ts"], e["ts"] + e["dur"]) for e in events)
    total, end = 0.0, -float("inf")
    for a, b in spans:
        if b > end:
            total += b - max(a, end)
            end = b
    return total


def read_trace(trace_dir: Path, module: str) -> List[Dict[str, Any]]:
    files = sorted(trace_dir.rglob("*.trace.json.gz"))
    if not files:
        fail(f"no trace was written under {trace_dir} (jax.profiler found no perfetto trace)")
    data = json.load(gzip.open(files[-1]))
    events = data["traceEvents"] if isinstance(data, dict) else data
    return [e for e in events if e.get("ph") == "X" and e.get("args", {}).get("hlo_module") == module
            and "hlo_op" in e.get("args", {})]


def profile(config: str, algo: str, seeds: int, iterations: int, overrides: Dict[str, Any], top: int):
    import jax
    import jax.numpy as jnp

    from pemjax.train import make_train

    base = B.make_config(config, algo, overrides)
    cfg = B.make_config(config, algo, {**overrides, "seeds": seeds, "eval_every": iterations, "checkpoint_every": 0,
                                       "total_steps": iterations * base.iteration_steps})
    train = make_train(cfg)
    keys, ids = jax.random.split(jax.random.PRNGKey(0), seeds), jnp.arange(seeds)
    compiled = jax.jit(jax.vmap(train)).lower(keys, ids).compile()
    hlo = compiled.as_text()
    module = re.search(r"HloModule\s+([\w.\-]+)", hlo).group(1)
    phase_of_op, containers = hlo_ops(hlo)
    jax.block_until_ready(compiled(keys, ids))   # warm-up, untimed
    keys = jax.random.split(jax.random.PRNGKey(1), seeds)
    t0 = time.perf_counter()
    jax.block_until_ready(compiled(keys, ids))   # the same call untraced: the profiler's overhead apart
    untraced = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as tmp:
        with jax.profiler.trace(tmp, create_perfetto_trace=True):
            t0 = time.perf_counter()
            jax.block_until_ready(compiled(keys, ids))
            wall = time.perf_counter() - t0
        events = read_trace(Path(tmp), module)
    if not events:
        fail(f"the trace holds no op events of module {module}: this jaxlib's CPU profiler does not record thunks")
    phase_us: Dict[str, float] = collections.Counter()
    op_us: Dict[str, float] = collections.Counter()
    for e in events:   # leaf thunks only: a loop's own event spans its body's
        name = e["args"]["hlo_op"]
        if name not in containers:
            phase_us[phase_of_op.get(name, "other")] += float(e["dur"])
            op_us[name] += float(e["dur"])
    steps = cfg.num_iterations * cfg.iteration_steps * seeds
    total_us = sum(phase_us.values())
    phases = [{"phase": p, "op_s": phase_us[p] / 1e6, "share": phase_us[p] / total_us,
               "us_per_env_step": phase_us[p] / steps} for p in (*reversed(PHASES), "other") if phase_us.get(p)]
    ops = [{"op": n, "phase": phase_of_op.get(n, "other"), "op_s": us / 1e6, "share": us / total_us}
           for n, us in op_us.most_common(top)]
    return {"config": config, "algo": algo, "seeds": seeds, "iterations": cfg.num_iterations,
            "env_steps": steps, "wall_s": wall, "untraced_wall_s": untraced, "op_s": total_us / 1e6,
            "outside_ops_s": max(wall - covered_us(events) / 1e6, 0.0), "env_steps_per_s": steps / wall,
            "thunk_events": len(events), "phases": phases, "top_ops": ops}


def print_profile(r: Dict[str, Any]) -> None:
    print(f"\n{r['config']} / {B.ALGO_LABEL.get(r['algo'], r['algo'])}, {r['seeds']} seed(s), {r['iterations']} "
          f"iterations = {r['env_steps']:,} env steps: wall {r['wall_s']:.3f} s traced, {r['untraced_wall_s']:.3f} s "
          f"untraced ({r['env_steps'] / r['untraced_wall_s']:,.0f} env-steps/s); ops {r['op_s']:.3f} s, outside ops "
          f"{r['outside_ops_s']:.3f} s")
    print("| phase | op time (s) | share | µs per env step |\n|---|---:|---:|---:|")
    for p in r["phases"]:
        print(f"| {p['phase']} | {p['op_s']:.3f} | {p['share']:.1%} | {p['us_per_env_step']:.2f} |")
    print("\n| op | phase | op time (s) | share |\n|---|---|---:|---:|")
    for o in r["top_ops"]:
        print(f"| `{o['op']}` | {o['phase']} | {o['op_s']:.3f} | {o['share']:.1%} |")


def main(argv=None) -> int:
    p = OneLineParser(prog="profile_trace", description=__doc__.splitlines()[0])
    p.add_argument("--config", default="harl-mpe", help=f"one of {', '.join([*B.CONFIGS, B.OFFPOLICY_CONFIG])}")
    p.add_argument("--algo", default="pem_happo", help="comma-separated algorithms (default pem_happo)")
    p.add_argument("--seeds", type=int, default=1, help="vmapped seeds (default 1)")
    p.add_argument("--iterations", type=int, default=5, help="iterations in the traced call (default 5)")
    p.add_argument("--top", type=int, default=12, help="ops listed by own time (default 12)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="config override, as for pemjax train (repeatable)")
    p.add_argument("--eigen-threads", action="store_true", help="keep XLA's multi-threaded Eigen pool")
    p.add_argument("--out", default=None, help="also write the profiles as JSON here")
    a = p.parse_args(argv)
    if a.config not in (*B.CONFIGS, B.OFFPOLICY_CONFIG):
        fail(f"--config {a.config!r} is unknown; valid: {', '.join([*B.CONFIGS, B.OFFPOLICY_CONFIG])}")
    if a.seeds < 1 or a.iterations < 1 or a.top < 1:
        fail("--seeds, --iterations and --top must be positive")
    algos = [x for x in a.algo.split(",") if x.strip()]
    try:
        overrides = nest(dict(parse_override(o) for o in a.overrides))
        for algo in algos:
            B.make_config(a.config, algo, overrides)
    except (ConfigError, KeyError) as e:
        fail(str(e).strip("'\""))
    load = B.load_average()
    results = [profile(a.config, algo, a.seeds, a.iterations, overrides, a.top) for algo in algos]
    for r in results:
        print_profile(r)
    print(f"\nload average {load} at start, {B.load_average()} at end (1/5/15 min)")
    if a.out:
        from pemjax.host.atomic import write_json
        write_json(a.out, {"machine": {**B.machine_info(), "xla_flags": os.environ.get("XLA_FLAGS", "")},
                           "load_average_start": load, "load_average_end": B.load_average(),
                           "args": {k: v for k, v in vars(a).items() if k != "out"}, "profiles": results})
        print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
