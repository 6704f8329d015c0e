"""Where a training iteration's time goes, for one env's default config (on-policy algorithms).

Three steady-state measurements, each after its compile and one warm-up call, all seeds vmapped
as in training:

1. the env alone: the auto-resetting env stepped with random actions in a ``lax.scan``, as many
   parallel envs as one iteration steps (``seeds x num_envs``);
2. whole iterations (rollout, GAE, the actor and critic updates, the deterministic evaluation every
   ``eval_every`` iterations) at ``ppo_epoch = critic_epoch = E`` for each ``E`` of ``--epochs``.

Time per env step is affine in E (the update's passes over the batch scale with E, nothing else
does), so two or more E give the split: the part that does not depend on E (rollout: policy and
critic forward passes plus the env; GAE; evaluation) and the cost of one epoch of actor and critic
updates. Printed per env step of all seeds together, with the load average at start.

    python benchmarks/profile_train.py [--env sar] [--algo pem_happo] [--seeds 4] [--epochs 1,5]
        [--iterations 10] [--set KEY=VALUE ...] [--out JSON]

XLA's flags are the caller's: the study scripts set ``--xla_cpu_multi_thread_eigen=false``,
``make train`` does not; run it both ways to compare.
"""
from __future__ import annotations

import os
import sys
import time

from pemjax.cli.util import OneLineParser, failer

fail = failer("profile_train")


def parse_args(argv=None):
    p = OneLineParser(prog="profile_train", description=__doc__.splitlines()[0])
    p.add_argument("--env", default="sar", help="registry env with a config file (default sar)")
    p.add_argument("--algo", default="pem_happo", help="an on-policy algorithm (default pem_happo)")
    p.add_argument("--seeds", type=int, default=4, help="vmapped seeds (default 4)")
    p.add_argument("--epochs", default="1,5", help="comma-separated PPO/critic epoch counts, two or more (default 1,5)")
    p.add_argument("--iterations", type=int, default=10, help="iterations per timed call (default 10)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="config override, as for pemjax train (repeatable)")
    p.add_argument("--out", default=None, help="also write the figures as JSON here (with machine and load)")
    a = p.parse_args(argv)
    try:
        a.epochs = sorted({int(e) for e in a.epochs.split(",") if e.strip()})
    except ValueError:
        fail(f"--epochs {a.epochs!r} must be whole numbers, e.g. 1,5")
    if len(a.epochs) < 2 or min(a.epochs) < 1:
        fail(f"--epochs needs two or more different counts >= 1; got {a.epochs}")
    if a.seeds < 1 or a.iterations < 1:
        fail("--seeds and --iterations must be positive")
    return a


def timed(fn, *args):
    """(compile + first call seconds, steady seconds of one more call)."""
    import jax
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    return first, time.perf_counter() - t0


def main(argv=None) -> int:
    a = parse_args(argv)
    import jax
    import jax.numpy as jnp

    from pemjax.algorithms import family_of
    from pemjax.config import ConfigError, load_config, nest, parse_override
    from pemjax.train import CompiledChunks, Engine, make_env

    try:
        over = nest(dict(parse_override(o) for o in a.overrides))
        base = load_config(a.env, a.algo, {**over, "seeds": a.seeds})
    except (ConfigError, ValueError) as e:
        fail(str(e))
    if family_of(base.algo) != "onpolicy":
        fail(f"--algo {a.algo}: the epoch split applies to the on-policy algorithms only")
    started, load = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), [round(v, 2) for v in os.getloadavg()]
    print(f"profile_train: {a.env} / {a.algo}, {a.seeds} seeds x {base.num_envs} envs x "
          f"{base.onpolicy.rollout_len}-step "
          f"rollouts, eval every {base.eval_every} iterations ({base.eval_episodes} episodes), load average "
          f"{os.getloadavg()[0]:.2f}, XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}", flush=True)

    # 1. the env alone, as many parallel envs as an iteration steps
    env = make_env(base)
    n, t = a.seeds * base.num_envs, base.onpolicy.rollout_len

    @jax.jit
    def env_only(key):
        obs, st = jax.vmap(env.reset)(jax.random.split(key, n))

        def body(st, k):
            ka, ks = jax.random.split(k)
            act = jax.vmap(env.sample_actions)(jax.random.split(ka, n))
            _, st, r, *_ = jax.vmap(env.step)(jax.random.split(ks, n), st, act)
            return st, r.sum()
        return jax.lax.scan(body, st, jax.random.split(key, t))[1].sum()

    first, dt = timed(env_only, jax.random.PRNGKey(0))
    env_us = dt / (n * t) * 1e6
    print(f"  env alone: {n * t / dt:,.0f} env-steps/s ({env_us:.2f} us per env step; compile {first:.1f} s)", flush=True)

    # 2. whole iterations at each epoch count
    per_step = {}
    for e in a.epochs:
        cfg = base.replace(ppo_epoch=e, critic_epoch=e, total_steps=a.iterations * base.batch_size)
        eng = Engine(cfg)
        chunks = CompiledChunks(eng)
        state = chunks.init(jax.random.split(jax.random.PRNGKey(0), a.seeds))
        ids = jnp.arange(a.seeds)
        n_blocks, rem = divmod(cfg.num_iterations, eng.every)
        fn = chunks.compiled(state, ids, n_blocks, rem)
        first, dt = timed(lambda s: fn(s, ids)[0], state)
        steps = a.iterations * cfg.batch_size * a.seeds
        per_step[e] = dt / steps * 1e6
        print(f"  {e} epoch(s): {steps / dt:,.0f} env-steps/s ({per_step[e]:.2f} us per env step; compile "
              f"{chunks.compile_time_s:.1f} s)", flush=True)
    # least squares of us-per-step = fixed + E * per_epoch
    es = list(per_step)
    mean_e, mean_t = sum(es) / len(es), sum(per_step.values()) / len(es)
    slope = sum((e - mean_e) * (per_step[e] - mean_t) for e in es) / sum((e - mean_e) ** 2 for e in es)
    fixed = mean_t - slope * mean_e
    cfg_e = base.onpolicy.ppo_epoch
    total = fixed + slope * cfg_e
    print(f"  split at the config's {cfg_e} epochs ({total:.2f} us per env step): actor + critic updates "
          f"{slope * cfg_e:.2f} us ({100 * slope * cfg_e / total:.0f}%; {slope:.2f} us per epoch), the rest "
          f"(rollout with the env, GAE, evaluation) {fixed:.2f} us ({100 * fixed / total:.0f}%), of which the "
          f"env alone {env_us:.2f} us ({100 * env_us / total:.0f}%)", flush=True)
    if a.out:
        from bench_train import load_average, machine_info
        from pemjax.host.atomic import write_json
        write_json(a.out, {
            "machine": {**machine_info(), "xla_flags": os.environ.get("XLA_FLAGS", ""), "started_utc": started,
                        "load_average_start": load, "load_average_end": load_average()},
            "args": {k: v for k, v in vars(a).items() if k != "out"},
            "env_alone_us_per_step": env_us, "us_per_step_by_epochs": {str(e): v for e, v in per_step.items()},
            "config_epochs": cfg_e, "us_per_step": total, "updates_us": slope * cfg_e, "rest_us": fixed,
            "env_steps_per_s": 1e6 / total})
        print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
