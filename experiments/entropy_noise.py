"""Does PEM denoise the entropy signal in training? The per-iteration, per-agent policy entropies
the runs logged, read back: the increments dH between iterations, their variance and their power
spectrum, per PEM reading and beta, against plain HAPPO.

Input: the run directories of ``experiments/pem_ablation.py`` (through its JSON) or any run
directories given with ``--runs`` (e.g. a HAPPO and a PEM+HAPPO run of ``mpe_table1.py``). For
every run (a seed, or a seed of a sweep point), every agent: ``dH[t] = H[t+1] - H[t]`` over the
logged iterations (``entropy_per_agent``: the agent's entropy averaged over its gradient steps of
that iteration, so this is the iteration-level signal, not the step-to-step one PEM's filter acts
on), its variance, and its periodogram (mean removed, |rfft|^2 / length), averaged over agents;
then, over seeds, the mean ± 95% CI of the variance, of the variance in the fast band (above a
quarter cycle per iteration, from the periodogram by Parseval), the share of the increments' power above a
quarter cycle per iteration (the fast half of the band), and the probability (bootstrap CI) that
the point's variance (and fast-band variance) is *lower* than plain HAPPO's on the same env and
than its matched-bonus control's (HAPPO with ``entropy_coef`` = the reading's effective gain at
the point's beta, when such a run is among the inputs). Compare with the filter responses of
docs/PEM.md: only the gradient reading filters anything, and it amplifies fast components.

    python experiments/entropy_noise.py [--ablation experiments/results/pem_ablation/pem_ablation.json]
        [--runs RUN_DIR ... --out DIR] [--series entropy_noise_series.npz] [--skip 10] [--out DIR]

Writes ``entropy_noise.json`` / ``.png`` and ``entropy_noise_series.npz`` (every run's config and
entropy series: ``--series`` recomputes the study from it without the run directories) into
``--out``: by default the directory of the ``--ablation`` JSON (or of the ``--series`` file), i.e.
the study's own; with ``--runs`` give the study directory they belong to.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import numpy as np

import _study  # the sibling module: this script's directory is first on sys.path
from pemjax.host.atomic import atomic_write, save_figure, write_json
from pemjax.cli.util import OneLineParser, failer
from pemjax.config import config_from_dict
from pemjax.analysis.stats import mean_ci95, probability_of_improvement_ci

fail = failer("entropy_noise")


def read_entropies(run_dir: Path) -> Tuple[Dict[str, Any], Dict[Tuple[int, int], np.ndarray]]:
    """A run directory's config and ``{(point, seed): entropies [iters, agents]}``."""
    cfg = json.loads((run_dir / "config.json").read_text())
    series: Dict[Tuple[int, int], List[Tuple[int, List[float]]]] = {}
    for line in (run_dir / "metrics.jsonl").read_text().splitlines():
        row = json.loads(line)
        if "entropy_per_agent" not in row:
            fail(f"{run_dir / 'metrics.jsonl'} has no entropy_per_agent; is it a pemjax run directory?")
        series.setdefault((int(row.get("point", 0)), int(row["seed"])), []).append(
            (int(row["iteration"]), row["entropy_per_agent"]))
    return cfg, {k: np.asarray([h for _, h in sorted(v)], np.float64) for k, v in series.items()}


def save_series(path: Path, run_dirs: List[Path], read: List[Tuple[Dict[str, Any], Dict]]) -> None:
    """Every run's config and entropy series in one compressed file (``--series`` reads it back), so
    the study can be recomputed without the run directories."""
    import io

    arrays = {"run_dirs": np.asarray([str(d) for d in run_dirs])}
    for r, (cfg, series) in enumerate(read):
        arrays[f"config_{r}"] = np.asarray(json.dumps(cfg))
        for (p, s), h in series.items():
            arrays[f"h_{r}_{p}_{s}"] = np.asarray(h, np.float64)
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, buf.getvalue())


def load_series(path: Path) -> Tuple[List[Path], List[Tuple[Dict[str, Any], Dict]]]:
    """``save_series``'s file -> (run directories, [(config, {(point, seed): entropies})])."""
    try:
        z = np.load(path)
        run_dirs = [Path(str(d)) for d in z["run_dirs"]]
        read = [(json.loads(str(z[f"config_{r}"])), {}) for r in range(len(run_dirs))]
        for name in z.files:
            if name.startswith("h_"):
                r, p, s = (int(v) for v in name[2:].split("_"))
                read[r][1][(p, s)] = z[name].astype(np.float64)
    except (OSError, ValueError, KeyError) as e:
        fail(f"{path} is not an entropy_noise series file ({e}); give the one entropy_noise.py wrote")
    return run_dirs, read


def increments_stats(h: np.ndarray, skip: int) -> Dict[str, Any]:
    """``h [iters, agents]`` -> variance of dH, its periodogram and fast-band power share (agent means)."""
    dh = np.diff(h[skip:], axis=0)                          # [T, agents]
    if dh.shape[0] < 4:
        fail(f"only {dh.shape[0]} entropy increments after --skip {skip}; train longer or lower --skip")
    dh = dh - dh.mean(axis=0)
    power = np.abs(np.fft.rfft(dh, axis=0)) ** 2 / dh.shape[0]   # [F, agents]
    freq = np.fft.rfftfreq(dh.shape[0])                     # cycles per iteration, 0..0.5
    total = power[1:].sum(axis=0)
    fast = power[freq > 0.25].sum(axis=0)
    # Parseval for the one-sided spectrum: var = sum_k w_k P_k / T, w = 2 except DC and Nyquist
    w = np.full(freq.shape, 2.0)
    w[0] = 1.0
    if dh.shape[0] % 2 == 0:
        w[-1] = 1.0
    fast_var = (w[:, None] * power)[freq > 0.25].sum(axis=0) / dh.shape[0]
    return {"var": float(dh.var(axis=0).mean()), "fast_share": float(np.mean(fast / np.maximum(total, 1e-30))),
            "fast_var": float(fast_var.mean()), "freq": freq, "power": power.mean(axis=1)}


def label_of(cfg: Dict[str, Any], point: Dict[str, float]) -> Tuple[str, Optional[float], str]:
    """(mode, beta, display label) of a run's point (``cfg``: its config.json, flat or sectioned)."""
    pem = {**cfg["pem"], **{k.removeprefix("pem."): v for k, v in point.items() if k.startswith("pem.")}}
    coef = point.get("entropy_coef", config_from_dict(cfg).onpolicy.entropy_coef)
    if pem["mode"] == "off":
        return "off", None, f"HAPPO (entropy_coef {coef:g})"
    mode = "gradient" if pem["mode"] == "gradient" else pem["roles"]
    return mode, float(pem["beta"]), f"{mode}, beta={pem['beta']:g}"


def analyse(run_dirs: List[Path], skip: int, read: List[Tuple[Dict[str, Any], Dict]]) -> List[Dict[str, Any]]:
    """Per run and sweep point, the increments' statistics over its seeds; ``read``: each run's
    (config, series), from ``read_entropies`` or ``load_series``."""
    groups = []
    for run_dir, (cfg, series) in zip(run_dirs, read):
        for p, point in enumerate(config_from_dict(cfg).sweep_points()):
            stats = [increments_stats(series[(p, s)], skip) for s in range(cfg["seeds"]) if (p, s) in series]
            mode, beta, label = label_of(cfg, point)
            groups.append({"run_dir": str(run_dir), "env": cfg["env"], "algo": cfg["algo"], "mode": mode, "beta": beta,
                           "label": f"{cfg['env']}: {label}",
                           "entropy_coef": point.get("entropy_coef", config_from_dict(cfg).onpolicy.entropy_coef),
                           "var": [st["var"] for st in stats], "fast_share": [st["fast_share"] for st in stats],
                           "fast_var": [st["fast_var"] for st in stats],
                           "freq": stats[0]["freq"].tolist(),
                           "power": np.mean([st["power"] for st in stats], axis=0).tolist()})
    return groups


def summarise(groups: List[Dict[str, Any]]) -> List[Dict[str, Any]]:
    bases = {}   # per env: the first plain-HAPPO run (entropy bonus 0.01) is the reference
    for g in groups:
        if g["mode"] == "off" and abs(g["entropy_coef"] - 0.01) < 1e-9:
            bases.setdefault(g["env"], g)
    from pem_ablation import matched_gain

    rows = []
    for g in groups:
        base = bases.get(g["env"])
        var_m, var_ci = mean_ci95(g["var"])
        fs_m, fs_ci = mean_ci95(g["fast_share"])
        fv_m, fv_ci = mean_ci95(g["fast_var"])
        row = {"label": g["label"], "env": g["env"], "mode": g["mode"], "beta": g["beta"], "seeds": len(g["var"]),
               "var_mean": float(var_m), "var_ci95": float(var_ci), "fast_share_mean": float(fs_m),
               "fast_share_ci95": float(fs_ci), "fast_var_mean": float(fv_m), "fast_var_ci95": float(fv_ci)}

        def lower(key, other):   # P(this point's value < other's) = P(-x > -y), with its CI
            p, (lo, hi) = probability_of_improvement_ci(-np.asarray(g[key]), -np.asarray(other[key]))
            return p, [lo, hi]

        if base is not None and g is not base:
            row["p_lower_var_than_happo"], row["p_lower_var_than_happo_ci95"] = lower("var", base)
            row["p_lower_fast_var_than_happo"], row["p_lower_fast_var_than_happo_ci95"] = lower("fast_var", base)
        if g["mode"] != "off":   # the matched-bonus control: HAPPO with this reading's gain at its beta
            gain = matched_gain(g["mode"], g["beta"])
            control = next((c for c in groups if c["env"] == g["env"] and c["mode"] == "off"
                            and abs(c["entropy_coef"] - gain) < 1e-6), None)
            if control is not None:
                row["control_entropy_coef"] = gain
                row["p_lower_var_than_control"], row["p_lower_var_than_control_ci95"] = lower("var", control)
                row["p_lower_fast_var_than_control"], row["p_lower_fast_var_than_control_ci95"] = \
                    lower("fast_var", control)
        rows.append(row)
    return rows


def table(rows) -> str:
    lines = ["| run | seeds | var(dH) (mean ± 95% CI) | fast-band var(dH) (f > 1/4) | fast-band share | "
             "P(var lower than HAPPO's) [CI] | P(fast var lower than HAPPO's) [CI] | "
             "P(var / fast var lower than the matched control's) [CI] |",
             "|---|---:|---|---|---|---|---|---|"]

    def p(r, key):
        return (f"{r[key]:.2f} [{r[key + '_ci95'][0]:.2f}, {r[key + '_ci95'][1]:.2f}]" if key in r else "—")

    for r in rows:
        ctl = (f"{p(r, 'p_lower_var_than_control')} / {p(r, 'p_lower_fast_var_than_control')} "
               f"(entropy_coef {r['control_entropy_coef']:g})" if "control_entropy_coef" in r else "—")
        lines.append(f"| {r['label']} | {r['seeds']} | {r['var_mean']:.3g} ± {r['var_ci95']:.2g} | "
                     f"{r['fast_var_mean']:.3g} ± {r['fast_var_ci95']:.2g} | "
                     f"{r['fast_share_mean']:.3f} ± {r['fast_share_ci95']:.3f} | {p(r, 'p_lower_var_than_happo')} | "
                     f"{p(r, 'p_lower_fast_var_than_happo')} | {ctl} |")
    return "\n".join(lines)


def plot(groups, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pem_ablation import BETA_REF, matched_gain

    shown = [g for g in groups if g["mode"] != "off" and g["beta"] == BETA_REF]     # the paper's beta
    keep_coefs = [0.01] + [matched_gain(g["mode"], BETA_REF) for g in shown]        # HAPPO and their controls
    shown += [g for g in groups if g["mode"] == "off" and any(abs(g["entropy_coef"] - c) < 1e-6 for c in keep_coefs)]
    fig, ax = plt.subplots(figsize=(6.5, 4), dpi=110)
    for g in sorted(shown, key=groups.index):
        f, pw = np.asarray(g["freq"])[1:], np.asarray(g["power"])[1:]
        ax.semilogy(f, pw, lw=1.2, ls="--" if g["mode"] == "off" else "-", label=g["label"])
    ax.set_xlabel("frequency (cycles per iteration)")
    ax.set_ylabel("power of the entropy increments dH")
    ax.set_title("entropy increments in training: periodogram, mean over agents and seeds")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path)


def main(argv=None) -> int:
    p = OneLineParser(prog="entropy_noise", description=__doc__.splitlines()[0])
    p.add_argument("--ablation", default=str(_study.RESULTS / "pem_ablation" / "pem_ablation.json"),
                   help="pem_ablation.py's JSON, whose run directories are read "
                        "(default experiments/results/pem_ablation/pem_ablation.json)")
    p.add_argument("--runs", nargs="*", default=None, metavar="RUN_DIR", help="run directories to read instead")
    p.add_argument("--series", default=None, metavar="FILE",
                   help="an entropy_noise_series.npz this script wrote: recompute from it, no run directories needed")
    p.add_argument("--skip", type=int, default=10, help="first iterations left out (the warm-up; default 10)")
    p.add_argument("--out", default=None, help="results directory (default: the --ablation JSON's or the "
                   "--series file's directory; with --runs required)")
    a = p.parse_args(argv)
    if a.skip < 0:
        fail(f"--skip {a.skip} must be >= 0")
    read = None
    if a.series:
        if not Path(a.series).is_file():
            fail(f"--series {a.series} does not exist; give the entropy_noise_series.npz a run of this script wrote")
        run_dirs, read = load_series(Path(a.series))
    elif a.runs:
        run_dirs = [Path(r) for r in a.runs]
    else:
        path = Path(a.ablation)
        if not path.is_file():
            fail(f"{path} does not exist; run experiments/pem_ablation.py first or give --runs RUN_DIR ...")
        run_dirs = [Path(r["run_dir"]) for r in json.loads(path.read_text())["runs"]]
    if read is None:
        missing = [d for d in run_dirs if not (d / "metrics.jsonl").is_file()]
        if missing:
            fail(f"{missing[0]} has no metrics.jsonl; pass pemjax run directories (or --series FILE)")
        if a.runs and a.out is None:
            fail("--runs: give --out DIR, the study directory these runs belong to (experiments/results/<study>)")
        read = [read_entropies(d) for d in run_dirs]
    if a.out is None:
        a.out = str(Path(a.series if a.series else a.ablation).parent)
    groups = analyse(run_dirs, a.skip, read)
    rows = summarise(groups)
    print(table(rows))
    out = Path(a.out)
    if not a.series:
        save_series(out / "entropy_noise_series.npz", run_dirs, read)
    write_json(out / "entropy_noise.json", {"args": {"runs": [str(d) for d in run_dirs], "skip": a.skip},
                                            "rows": rows, "spectra": groups})
    plot(groups, out / "entropy_noise.png")
    print(f"wrote {out / 'entropy_noise.json'} and {out / 'entropy_noise.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
