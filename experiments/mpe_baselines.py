"""Random and scripted MPE baselines on both versions, the scale trained returns are read on:

    python experiments/mpe_baselines.py [--envs spread,reference] [--versions v2,v3]
        [--actions continuous,discrete] [--episodes 500] [--seed 0] [--optimum-iters 3000]
        [--out experiments/results/mpe_baselines/mpe_baselines.json]

For every (env, version, action space) it plays ``--episodes`` fresh episodes of uniformly random
actions and of the scripted policy (``envs.mpe.scripted``: spread's greedy landmark assignment,
reference's talking policy) and prints the mean team return (sum over agents and the 25 steps,
the scale of the paper's Table 1) with its 95% CI. v2 = PettingZoo 1.22's simple_*_v2 (what the
paper ran), v3 = mpe2's simple_*_v3 (this project's default).

On continuous reference it also plays, on the same episodes, the *optimal* force plans
(``envs.mpe.baselines.optimal_plan_returns``): ``optimal, privileged``, ``optimal, talking`` and
``optimal, first_word`` (see that module). ``--optimum-iters 0`` skips them.
"""
from __future__ import annotations

import sys
from typing import Dict, List, Optional

import jax
import numpy as np

import envs
from envs.mpe.baselines import ACTIONS, OPTIMUM_MODES, SCRIPTED, VERSIONS, reference_optimal_returns, team_returns
from pemjax.host.atomic import write_json
from pemjax.cli.util import OneLineParser, comma_list, failer
from pemjax.analysis.stats import mean_ci95


def measure(names: List[str], versions: List[str], actions: List[str], episodes: int, seed: int,
            optimum_iters: int = 3000) -> List[Dict]:
    rows = []
    for name in names:
        for version in versions:
            for act in actions:
                env = envs.make(name, version=version, continuous=act == "continuous")
                key = jax.random.PRNGKey(seed)
                players = [("random", lambda env=env: team_returns(env, lambda k, obs: env.sample_actions(k), key, episodes)),
                           ("scripted", lambda env=env: team_returns(env, SCRIPTED[name](env), key, episodes))]
                if name == "reference" and act == "continuous" and optimum_iters > 0:
                    players += [(f"optimal, {mode}", lambda env=env, mode=mode: reference_optimal_returns(
                        env, key, episodes, mode, optimum_iters)) for mode in OPTIMUM_MODES]
                for policy, play in players:
                    x = play()
                    mean, ci = mean_ci95(x)
                    rows.append({"env": name, "version": version, "actions": act, "policy": policy,
                                 "episodes": episodes, "team_return_mean": float(mean),
                                 "team_return_ci95": float(ci), "team_return_std": float(np.std(x, ddof=1))})
    return rows


def table(rows: List[Dict]) -> str:
    lines = ["| env | version | actions | policy | team return (mean ± 95% CI) | episodes |", "|---|---|---|---|---|---:|"]
    for r in rows:
        lines.append(f"| {r['env']} | {r['version']} | {r['actions']} | {r['policy']} | "
                     f"{r['team_return_mean']:.2f} ± {r['team_return_ci95']:.2f} | {r['episodes']} |")
    return "\n".join(lines)


def main(argv: Optional[List[str]] = None) -> int:
    fail = failer("mpe baselines")
    p = OneLineParser(prog="mpe baselines", description=__doc__.splitlines()[0])
    p.add_argument("--envs", default="spread,reference", help="comma-separated: spread, reference")
    p.add_argument("--versions", default="v2,v3", help="comma-separated: v2 (PettingZoo 1.22), v3 (mpe2)")
    p.add_argument("--actions", default="continuous", help="comma-separated: continuous, discrete")
    p.add_argument("--episodes", type=int, default=500, help="episodes per policy (default 500)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--optimum-iters", type=int, default=3000,
                   help="projected-Adam steps of reference's optimal plans (default 3000; 0 skips them)")
    p.add_argument("--out", default=None, help="also write the rows as JSON here")
    a = p.parse_args(argv)
    names = comma_list(a.envs, "--envs", tuple(SCRIPTED), fail)
    versions = comma_list(a.versions, "--versions", VERSIONS, fail)
    actions = comma_list(a.actions, "--actions", ACTIONS, fail)
    if a.episodes < 2:
        fail(f"--episodes {a.episodes} must be >= 2 (for a CI)")
    if a.optimum_iters < 0:
        fail(f"--optimum-iters {a.optimum_iters} must be >= 0 (0 skips the optimal plans)")
    rows = measure(names, versions, actions, a.episodes, a.seed, a.optimum_iters)
    print(table(rows))
    if a.out:
        write_json(a.out, {"args": {"envs": names, "versions": versions, "actions": actions,
                                    "episodes": a.episodes, "seed": a.seed, "optimum_iters": a.optimum_iters},
                                    "rows": rows})
        print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
