"""Scripted and random SAR baselines, evaluated in one vmapped call:

    python experiments/sar_baselines.py [--env sar] [--episodes 256] [--seed 0]

Prints, for each policy, the mean normalized return (rescued / victims at episode end, the
paper's Fig. 3 axis) and the mean team return over ``--episodes`` episodes, with 95% CIs.
"""
from __future__ import annotations

import argparse
import sys

import jax

import envs
from envs.sar.baselines import SAR_NAMES, evaluate
from envs.sar.scripted import scripted_policy
from pemjax.analysis.stats import mean_ci95


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="sar", help=f"one of {', '.join(SAR_NAMES)}")
    p.add_argument("--episodes", type=int, default=256, help="episodes per policy (default 256)")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    if a.env not in SAR_NAMES:
        print(f"sar baselines: error: unknown env {a.env!r}; valid: {', '.join(SAR_NAMES)}", file=sys.stderr)
        return 2
    if a.episodes < 2:
        print(f"sar baselines: error: --episodes {a.episodes} must be >= 2 (for a CI)", file=sys.stderr)
        return 2
    env = envs.make(a.env)
    key = jax.random.PRNGKey(a.seed)
    policies = {"scripted": scripted_policy(env), "random": lambda k, obs: env.sample_actions(k)}
    print(f"{a.env}: {a.episodes} episodes per policy, max_steps={env.max_steps}")
    print("| policy | normalized return (mean ± 95% CI) | team return (mean ± 95% CI) |")
    print("|---|---|---|")
    for name, pol in policies.items():
        r = evaluate(env, pol, key, a.episodes)
        (nm, nc), (tm, tc) = mean_ci95(r["normalized_return"]), mean_ci95(r["team_return"])
        print(f"| {name} | {nm:.3f} ± {nc:.3f} | {tm:.2f} ± {tc:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
