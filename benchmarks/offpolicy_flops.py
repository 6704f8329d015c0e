"""How much arithmetic HARL's MATD3 settings ask for: XLA's own count (``cost_analysis``) of one
critic update and one actor update on spread v2, per iteration, and the sustained rate that a run of
``--steps`` env steps x ``--seeds`` seeds in ``--minutes`` would need. Compiles two functions; trains
nothing.

    python benchmarks/offpolicy_flops.py [--steps 5e6] [--seeds 4] [--minutes 30]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Dict, List, Optional

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402


def _flops(f, *args) -> float:
    """XLA's flop count of ``jit(f)(*args)`` (the functions counted have no loops, which XLA would
    count once)."""
    ca = jax.jit(f).lower(*args).compile().cost_analysis()
    return float((ca[0] if isinstance(ca, list) else ca)["flops"])


def matd3_flops(overrides: Optional[dict] = None) -> Dict[str, float]:
    """Flops of MATD3's critic update and actor update (all agents at once) under the MPE config,
    and per iteration (``groups`` x (``policy_freq`` critic updates + 1 actor update))."""
    from pemjax.algorithms.offpolicy import OffPolicy
    from pemjax.config import load_config
    from pemjax.train import make_env

    cfg = load_config("spread", "matd3", {"env_kwargs": {"version": "v2", "continuous": True}, **(overrides or {})})
    env = make_env(cfg)
    alg = OffPolicy(cfg, env)
    learner = alg.learner
    ls = learner.init(jax.random.PRNGKey(0))
    batch = jax.tree_util.tree_map(lambda x: jnp.zeros((cfg.offpolicy.replay_batch_size,) + x.shape, x.dtype),
                                   alg.transition_like())
    key = jax.random.PRNGKey(1)
    critic = _flops(learner._critic_step, ls, batch, key)
    actor = _flops(learner._actor_step, ls, batch, key)
    return {"critic_update": critic, "actor_update": actor, "groups": alg.groups,
            "policy_freq": cfg.offpolicy.policy_freq,
            "steps_per_iteration": alg.steps_per_iteration,
            "per_iteration": alg.groups * (cfg.offpolicy.policy_freq * critic + actor),
            "batch": cfg.offpolicy.replay_batch_size, "hidden": tuple(cfg.hidden), "num_agents": env.num_agents,
            "obs_dim": max(env.obs_dims), "action_dim": env.action_dim, "global_state_dim": env.global_state_dim}


def main(argv: Optional[List[str]] = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=float, default=5e6, help="env steps per seed (default 5e6, HARL's)")
    ap.add_argument("--seeds", type=int, default=4, help="seeds (default 4)")
    ap.add_argument("--minutes", type=float, default=30.0, help="wall-clock budget (default 30)")
    args = ap.parse_args(argv)
    if args.steps <= 0 or args.seeds < 1 or args.minutes <= 0:
        ap.error("--steps and --minutes must be > 0 and --seeds >= 1")
    f = matd3_flops()
    total = f["per_iteration"] * args.steps / f["steps_per_iteration"] * args.seeds
    need = total / (args.minutes * 60)
    print(f"MATD3, spread v2, HARL's MPE settings (batch {f['batch']}, hidden {list(f['hidden'])}): "
          f"critic update {f['critic_update'] / 1e9:.3f} GFLOP, actor update (all agents) "
          f"{f['actor_update'] / 1e9:.3f} GFLOP")
    print(f"per iteration ({f['steps_per_iteration']} env steps: {f['groups']} x ({f['policy_freq']} critic + "
          f"1 actor)): {f['per_iteration'] / 1e9:.2f} GFLOP")
    print(f"{args.steps:.3g} steps x {args.seeds} seeds: {total / 1e12:.1f} TFLOP; in {args.minutes:g} min: "
          f"{need / 1e9:.0f} GFLOP/s sustained")
    return {**f, "total": total, "needed_flops_per_s": need}


if __name__ == "__main__":
    main()
