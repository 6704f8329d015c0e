"""The paper's Table 1 measured: its eight algorithms, and every other one that acts continuously, on
MPE spread and reference.

Continuous actions, HARL's MPE settings (``pemjax/configs/mpe.toml``), ``--seeds`` seeds trained at
once per (env, algo) cell, on PettingZoo 1.22's v2 tasks by default (what the paper ran; ``--mpe-version
v3`` for mpe2's). After every cell the JSON, the table and the figure are rewritten, so a study cut
short keeps its finished cells and ``--resume`` continues it.

Per cell, over seeds: **Final** = the mean of each seed's last deterministic evaluation (32 fresh
episodes, team return = sum over agents and steps), **Mean** = the mean of each seed's whole
evaluation curve (every ``eval_every`` iterations), **Std** = the standard deviation across seeds of
the seeds' Final values (ddof 1; the paper does not say what its Std is a deviation of); then the
Final's IQM with a stratified-bootstrap 95% CI, its mean with a Student-t 95% CI, the wall time,
and the paper's Final / Mean / Std beside ours. Then, for every algorithm X that has a PEM variant
here, the probability that PEM+X's Final beats X's (Mann-Whitney over seed pairs) with its
bootstrap 95% CI, per env and over both envs (stratified). The figure: eval curves, mean ± 95% CI
bands, one panel per env (the paper's Fig. 1).

    python experiments/mpe_table1.py [--steps 2e6] [--seeds 8] [--envs spread,reference]
        [--algos mappo,happo,pem_happo,haa2c,pem_haa2c,hatrpo,matd3,hatd3,pem_hatrpo,pem_mappo,masac
                 (the default: the paper's rows, then the registry's other continuous-action algorithms)]
        [--mpe-version v2|v3] [--entropy-measure mean|minibatch_sum] [--resume] [--seed-offset 0]
        [--out experiments/results/table1_<budget>, e.g. table1_2m] [--runs runs/mpe_table1] [--no-progress]
    python experiments/mpe_table1.py --merge A/mpe_table1_v2.json B/mpe_table1_v2.json --out DIR

Writes ``mpe_table1_<version>.json`` / ``.png`` into ``--out``. A long study can be run in parts:
``--seed-offset K`` trains seeds K .. K+seeds-1, exactly the keys those seeds have in one larger call
(each part with its own ``--out``), and ``--merge`` joins the parts' cells into one table (per-seed
curves in seed order, the statistics over all seeds, ``wall s`` the parts' sum); seeds may not repeat
within a cell. ``--entropy-measure minibatch_sum`` trains every cell with HARL's continuous-action
entropy term as it was before its 2024-10 fix (the sum over the minibatch, ``Config.entropy_measure``);
a study, its resume and its merges are in one regime.
"""
from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import Any, Dict, List, Sequence

import numpy as np

import _study  # the sibling module: this script's directory is first on sys.path

if __name__ == "__main__":
    _study.single_threaded_eigen()

from pemjax.algorithms import algos_for, family_of  # noqa: E402
from pemjax.host.atomic import write_json  # noqa: E402
from pemjax.cli.util import OneLineParser, failer  # noqa: E402
from pemjax.config import load_config  # noqa: E402
from pemjax.analysis.stats import iqm_ci, mean_ci95  # noqa: E402

ENVS = ("spread", "reference")
#: the paper's Table 1 (Final, Mean, Std) on PettingZoo 1.22's simple_spread_v2 / simple_reference_v2,
#: read from its text (two cells are garbled there: HATRPO's reference Mean is read as -23.89 and
#: MATD3's as -13.39, whose minus sign is missing in the text)
PAPER = {
    "spread": {"mappo": (-76.95, -83.96, 7.95), "happo": (-61.64, -71.73, 10.85),
               "pem_happo": (-59.78, -72.42, 9.69), "haa2c": (-106.21, -104.72, 4.99),
               "pem_haa2c": (-102.58, -104.56, 5.09), "hatrpo": (-70.69, -74.61, 8.72),
               "matd3": (-61.08, -73.12, 4.20), "hatd3": (-63.72, -74.27, 3.88)},
    "reference": {"mappo": (-8.88, -17.34, 9.30), "happo": (-9.37, -20.24, 10.04),
                  "pem_happo": (-9.17, -20.88, 10.21), "haa2c": (-34.23, -38.58, 4.16),
                  "pem_haa2c": (-30.61, -37.70, 3.32), "hatrpo": (-11.11, -23.89, 9.95),
                  "matd3": (-9.54, -13.39, 3.42), "hatd3": (-9.21, -13.07, 3.31)},
}
#: the paper's Table 1 rows (MATD3 / HATD3 are the off-policy family, on the same continuous tasks)
TABLE1_ALGOS = tuple(PAPER["spread"])
#: the default cells: the paper's rows, then every other algorithm of the registry that acts
#: continuously (PEM+HATRPO, PEM+MAPPO, MASAC), which have no paper figure
DEFAULT_ALGOS = TABLE1_ALGOS + tuple(a for a in algos_for(continuous=True) if a not in TABLE1_ALGOS)
DEFAULT_STEPS = "2e6"
fail = failer("mpe_table1")


def parse_args(argv=None):
    p = OneLineParser(prog="mpe_table1", description=__doc__.splitlines()[0])
    _study.add_common_arguments(p, "mpe_table1", DEFAULT_STEPS, ENVS, ENVS, DEFAULT_ALGOS, default_seeds=8,
                                study="table1_{budget}")
    p.add_argument("--mpe-version", choices=("v2", "v3"), default="v2",
                   help="v2 (PettingZoo 1.22, the paper's tasks, default) or v3 (mpe2, this project's default env)")
    p.add_argument("--entropy-measure", choices=("mean", "minibatch_sum"), default="mean",
                   help="the on-policy entropy term: the per-sample mean (default) or HARL's pre-fix sum over the "
                        "minibatch (config key entropy_measure)")
    p.add_argument("--resume", action="store_true",
                   help="keep the cells already in --out's mpe_table1_<version>.json (same --steps, --seeds, "
                        "--seed-offset, --mpe-version and --entropy-measure) and run only the others")
    p.add_argument("--seed-offset", type=int, default=0,
                   help="train seeds OFFSET .. OFFSET+seeds-1 (default 0): the same seeds a larger call trains, so "
                        "a study's seeds can be run in parts (each with its own --out) and joined with --merge")
    p.add_argument("--merge", nargs="+", metavar="JSON",
                   help="train nothing: join the cells of these mpe_table1 results (same --mpe-version and steps, "
                        "disjoint seeds per cell) into --out's mpe_table1_<version>.json / .png")
    a = p.parse_args(argv)
    out_given = a.out is not None
    _study.check_common_arguments(a, fail, ENVS, example="2e6")
    if a.seed_offset < 0:
        fail(f"--seed-offset {a.seed_offset} must be an integer >= 0 (the index of the first seed)")
    if a.merge and a.resume:
        fail("--merge trains nothing, so --resume has no meaning with it; drop one")
    if a.merge:
        merge_sources(a)
        if not out_given:
            a.out = _study.default_out(a)   # the merged results' budget
    else:
        _study.make_configs(a, lambda e, al, st, se: config_for(e, al, st, se, a.mpe_version, a.seed_offset,
                                                                entropy_measure=a.entropy_measure), fail)
    return a


def config_for(env: str, algo: str, steps: int, seeds: int, version: str = "v2", seed_offset: int = 0,
               entropy_measure: str = "mean"):
    # HARL's MPE settings are the env files' defaults; only the budget, seeds, version and (for the
    # on-policy family) the entropy measure are set here
    over = {"total_steps": steps, "seeds": seeds, "seed_offset": seed_offset,
            "env_kwargs": {"continuous": True, "version": version}}
    if entropy_measure != "mean" and family_of(algo) == "onpolicy":
        over["entropy_measure"] = entropy_measure
    return load_config(env, algo, over)


def cell_stats(row: Dict[str, Any]) -> Dict[str, Any]:
    """Final / Mean / Std and the robust statistics of one cell's per-seed finals and curves."""
    curve = np.asarray(row["curve_eval_return"], np.float64)          # [seeds, evals]
    finals = curve[:, -1]
    iqm, (lo, hi) = iqm_ci(finals)
    mean, ci = mean_ci95(finals)
    return {"final": float(mean), "final_ci95": float(ci), "mean": float(curve.mean()),
            "std": float(np.std(finals, ddof=1)) if len(finals) > 1 else 0.0,
            "iqm": iqm, "iqm_ci95": [lo, hi]}


def fmt_paper(env: str, algo: str) -> str:
    ref = PAPER.get(env, {}).get(algo)
    return "—" if ref is None else f"{ref[0]:.2f} / {ref[1]:.2f} / {ref[2]:.2f}"


def results_table(rows: Sequence[Dict[str, Any]], version: str) -> str:
    paper = "paper's Final / Mean / Std" + ("" if version == "v2" else " (v2: another scale)")
    lines = [f"| env | algo | seeds | Final | Mean | Std | IQM of Final (95% CI) | Final mean ± 95% CI | wall s | {paper} |",
             "|---|---|---:|---:|---:|---:|---|---|---:|---|"]
    for r in rows:
        s = r["stats"]
        lines.append(f"| {r['env']} | {_study.label(r['algo'])} | {r['seeds']} | {s['final']:.2f} | {s['mean']:.2f} | "
                     f"{s['std']:.2f} | {s['iqm']:.2f} [{s['iqm_ci95'][0]:.2f}, {s['iqm_ci95'][1]:.2f}] | "
                     f"{s['final']:.2f} ± {s['final_ci95']:.2f} | {r['wall_s']:.0f} | {fmt_paper(r['env'], r['algo'])} |")
    return "\n".join(lines)


def pem_comparisons(rows: Sequence[Dict[str, Any]]) -> List[Dict[str, Any]]:
    """P(PEM+X's Final > X's) with its bootstrap CI, per env and stratified over the envs both have."""
    finals = {(r["env"], r["algo"]): np.asarray(r["curve_eval_return"], np.float64)[:, -1] for r in rows}
    return _study.pem_comparisons(finals, ENVS)


def comparisons_table(comps: Sequence[Dict[str, Any]]) -> str:
    lines = ["| comparison | env | P(PEM variant's Final > base's) | 95% CI | seeds each |", "|---|---|---:|---|---:|"]
    for c in comps:
        lines.append(f"| {_study.label(c['pem'])} vs {_study.label(c['base'])} | {c['env']} | {c['p']:.2f} | "
                     f"[{c['ci95'][0]:.2f}, {c['ci95'][1]:.2f}] | {c['seeds']} |")
    return "\n".join(lines)


def plot_curves(rows: Sequence[Dict[str, Any]], version: str, path: Path) -> None:
    def decorate(ax, env):
        ax.set_title(f"{env} {version} (continuous), mean ± 95% CI over seeds")
        ax.set_ylabel("eval team return")
        ax.legend(loc="lower right", fontsize=7)

    _study.plot_panels(rows, "eval_return", decorate, path)


def result_json(a, rows, complete: bool) -> Dict[str, Any]:
    return {"complete": complete, "mpe_version": a.mpe_version,
            "args": {"steps": a.steps, "seeds": a.seeds, "seed_offset": a.seed_offset, "envs": a.envs,
                     "algos": a.algos, "mpe_version": a.mpe_version, "entropy_measure": a.entropy_measure},
            "machine": _study.machine(),
            "xla_flags": os.environ.get("XLA_FLAGS", ""), "paper": PAPER,
            "config_note": "continuous actions, HARL's MPE settings (pemjax/configs/mpe.toml); Std = std over "
                           "seeds of the Final (ddof 1)",
            "runs": rows, "pem_comparisons": pem_comparisons(rows)}


def merge_sources(a) -> None:
    """``--merge``: read the named results (their cells of --envs / --algos) into ``a.merge_sources``,
    one-line errors first; sets ``a.steps`` to theirs, ``a.seeds`` / ``a.seed_offset`` to None (a
    merged cell's seeds are its ``seed_indices``)."""
    sources, steps = [], set()
    for path in a.merge:
        try:
            res = json.loads(Path(path).read_text())
            version, runs, made = res["mpe_version"], res["runs"], res["args"]["steps"]
            measure = res["args"].get("entropy_measure", "mean")   # older results: the mean
        except (OSError, ValueError, KeyError, TypeError) as e:
            fail(f"--merge: {path} is not an mpe_table1 result ({e}); give the mpe_table1_<version>.json files")
        if measure != a.entropy_measure:
            fail(f"--merge: {path} was trained with --entropy-measure {measure}, not {a.entropy_measure}; give "
                 f"--entropy-measure {measure} (a merge is in one regime)")
        if version != a.mpe_version:
            fail(f"--merge: {path} is on MPE {version}, not --mpe-version {a.mpe_version}; give --mpe-version "
                 f"{version} or leave it out")
        steps.add(made)
        sources.append((str(path), [r for r in runs if r["env"] in a.envs and r["algo"] in a.algos]))
    if len(steps) > 1:
        fail(f"--merge: the results have different --steps ({', '.join(str(s) for s in sorted(steps))}); "
             f"merge runs of one budget")
    if not any(rows for _, rows in sources):
        fail("--merge: the results hold no cell of --envs / --algos")
    a.merge_sources, a.steps, a.seeds, a.seed_offset = sources, steps.pop(), None, None


def merged_rows(a) -> List[Dict[str, Any]]:
    """The cells of ``a.merge_sources`` joined seed by seed, in --envs x --algos order, with stats."""
    order = {(e, al): i for i, (e, al) in enumerate((e, al) for e in a.envs for al in a.algos)}
    rows = sorted(_study.merge_rows(a.merge_sources, fail, "eval_return"), key=lambda r: order[(r["env"], r["algo"])])
    for r in rows:
        r["stats"] = cell_stats(r)
    return rows


def main(argv=None) -> int:
    a = parse_args(argv)
    out_dir, runs_root = Path(a.out), Path(a.runs)
    name = f"mpe_table1_{a.mpe_version}"
    json_path, png_path = out_dir / f"{name}.json", out_dir / f"{name}.png"
    if a.merge:
        rows = merged_rows(a)
        result = result_json(a, rows, True)
        result["merged_from"] = list(a.merge)
        print(results_table(rows, a.mpe_version))
        write_json(json_path, result)
        plot_curves(rows, a.mpe_version, png_path)
        print(f"wrote {json_path} and {png_path}")
        return 0
    rows = (_study.previous_rows(json_path, a, fail,
                                 keys=("steps", "seeds", "seed_offset", "mpe_version", "entropy_measure"))
            if a.resume else [])

    def run_cell(cfg):
        r = _study.train_row(cfg, runs_root, not a.no_progress, "eval_return")
        r["stats"] = cell_stats(r)
        return r

    def summary(r):
        s = r["stats"]
        return (f"Final {s['final']:.2f} ± {s['final_ci95']:.2f}, Mean {s['mean']:.2f}, Std {s['std']:.2f}, "
                f"IQM {s['iqm']:.2f}; paper {fmt_paper(r['env'], r['algo'])}; wall {r['wall_s']:.0f} s")

    def save(rows, complete):
        write_json(json_path, result_json(a, rows, complete))
        plot_curves(rows, a.mpe_version, png_path)

    rows = _study.run_cells(a, json_path, rows, run_cell, summary, save, tag=f" {a.mpe_version}")
    result = result_json(a, rows, True)
    print()
    print(results_table(rows, a.mpe_version))
    if result["pem_comparisons"]:
        print()
        print(comparisons_table(result["pem_comparisons"]))
    write_json(json_path, result)
    plot_curves(rows, a.mpe_version, png_path)
    print(f"wrote {json_path} and {png_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
