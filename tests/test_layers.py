"""The import graph of the project's two packages points one way: ``envs`` (the environments)
imports nothing from ``pemjax`` (the trainer), and no two modules import each other. Every import
counts, function-level ones included (read with ``ast``). Longer loops through a package's
``__init__`` (a submodule calling ``envs.make``) are Python's ordinary package pattern and allowed."""
import ast
import sys
from collections import defaultdict

from conftest import ROOT

PACKAGES = ("envs", "pemjax")


def _modules():
    mods = {}
    for pkg in PACKAGES:
        for f in (ROOT / pkg).rglob("*.py"):
            name = ".".join(f.relative_to(ROOT).with_suffix("").parts)
            mods[name.removesuffix(".__init__")] = f
    return mods


def import_graph():
    """``{module: {project modules it imports}}``; ``from pkg import sub`` is an edge to ``pkg.sub``."""
    mods = _modules()
    graph = defaultdict(set)
    for name, f in mods.items():
        package = name if f.name == "__init__.py" else name.rpartition(".")[0]
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    parts = package.split(".")[: len(package.split(".")) - node.level + 1]
                    mod = ".".join(parts + ([node.module] if node.module else []))
                else:
                    mod = node.module
                subs = [f"{mod}.{a.name}" for a in node.names if f"{mod}.{a.name}" in mods]
                targets = subs + ([mod] if len(subs) < len(node.names) else [])
            else:
                continue
            for t in targets:
                while t and t not in mods:       # ``import a.b.c`` of a name inside module a.b
                    t = t.rpartition(".")[0]
                if t and t != name:
                    graph[name].add(t)
    return mods, graph


def mutual_imports(graph):
    """The pairs of modules that import each other."""
    return sorted({tuple(sorted((a, b))) for a in graph for b in graph[a] if a in graph.get(b, ())})


def test_envs_imports_nothing_from_pemjax_and_no_two_modules_import_each_other():
    mods, graph = import_graph()
    assert len(mods) > 50 and graph["pemjax.train"] >= {"envs", "pemjax.config"}    # the walk sees imports
    upward = sorted((a, b) for a in graph for b in graph[a] if a.startswith("envs") and b.startswith("pemjax"))
    assert not upward, f"envs must not import pemjax: {upward}"
    assert not mutual_imports(graph), f"modules that import each other: {mutual_imports(graph)}"


def test_the_checks_find_planted_faults(tmp_path, monkeypatch):
    assert mutual_imports({"envs.a": {"envs.b"}, "envs.b": {"envs.a", "envs.c"}, "envs.c": set()}) == [
        ("envs.a", "envs.b")]
    # a planted tree: a function-level upward import and a relative import back
    for rel, text in (("envs/__init__.py", ""), ("envs/x.py", "def f():\n    from pemjax.y import g\n"),
                      ("pemjax/__init__.py", ""), ("pemjax/y.py", "from . import z\n"),
                      ("pemjax/z.py", "import pemjax.y\n")):
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(text)
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    _, graph = import_graph()
    assert graph["envs.x"] == {"pemjax.y"} and mutual_imports(graph) == [("pemjax.y", "pemjax.z")]


def test_committed_results_and_docs_name_no_machine_paths():
    """Every committed result, doc and config file is portable: no absolute path of a machine's
    directories (run directories are recorded relative to the repository, see
    ``experiments/_study.py --portable``)."""
    import re
    import subprocess

    files = subprocess.run(["git", "ls-files", "*.json", "*.md", "*.toml"], cwd=ROOT, capture_output=True,
                           text=True, check=True).stdout.split()
    assert any(f.startswith("experiments/results/") for f in files)
    pattern = re.compile(r'(?:^|[^\w.~])/(?:work|root|tmp|home|Users|mnt|opt|var|srv)/')
    bad = [f for f in files if (ROOT / f).is_file() and pattern.search((ROOT / f).read_text(errors="replace"))]
    assert not bad, f"absolute machine paths in committed files (make them relative): {bad}"


def test_make_portable_rewrites_only_absolute_paths():
    import importlib.util

    spec = importlib.util.spec_from_file_location("_study_portable", ROOT / "experiments" / "_study.py")
    study = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(study)
    res = {"runs": [{"run_dir": str(ROOT / "runs" / "x" / "20261221_spread_happo"), "wall_s": 3.0},
                    {"run_dir": "/elsewhere/runs/20261221_spread_mappo", "note": "a / b"}], "flags": "/x"}
    assert study.make_portable(res) == {
        "runs": [{"run_dir": "runs/x/20261221_spread_happo", "wall_s": 3.0},
                 {"run_dir": "20261221_spread_mappo", "note": "a / b"}], "flags": "/x"}
    assert study.portable_path(ROOT / "runs" / "y") == "runs/y"


def _tracked():
    import subprocess

    return subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()


def test_results_hold_one_directory_per_study_with_undated_names():
    """``experiments/results/`` is one directory per study (experiments/README.md, "Results layout"):
    no file at its top level, and no name under it carries a date or a time (those are in the
    result files' ``machine``)."""
    import re

    rel = [f.split("/")[2:] for f in _tracked() if f.startswith("experiments/results/")]
    assert len({r[0] for r in rel}) > 10
    loose = ["/".join(r) for r in rel if len(r) < 2]
    assert not loose, f"files at the top of experiments/results/ (give each study a directory): {loose}"
    dated = sorted({"/".join(r) for r in rel if any(re.search(r"20\d{6}|\d{4}-\d{2}-\d{2}", p) for p in r)})
    assert not dated, f"dated names under experiments/results/ (keep the date in the file's machine): {dated}"


def results_paths_missing(text: str, tracked, relative_to_experiments: bool = False):
    """The ``experiments/results/...`` paths ``text`` names that no tracked file backs. ``{a,b}``
    is expanded; ``<placeholder>``, ``seedK`` and ``.*`` match anything; with
    ``relative_to_experiments`` a bare ``results/...`` counts too (experiments/README.md's own)."""
    import fnmatch
    import itertools
    import re

    prefix = r"(?:experiments/|(?<![\w/.-]))results/" if relative_to_experiments else r"experiments/results/"
    missing = []
    for m in re.finditer(prefix + r"[^\s`'\"()\[\]|]*", text):
        path = m.group(0).rstrip(".,;:")
        if relative_to_experiments and not path.startswith("experiments/"):
            path = "experiments/" + path
        parts = re.split(r"\{([^{}]*)\}", path)
        for combo in itertools.product(*[p.split(",") if i % 2 else [p] for i, p in enumerate(parts)]):
            pat = re.sub(r"<[^>]*>|(?<=seed)K\b|(?<=seeds)K-L\b", "*", "".join(combo)).rstrip("/")
            if not any(fnmatch.fnmatchcase(t, pat) or fnmatch.fnmatchcase(t, pat + "/*") for t in tracked):
                missing.append(m.group(0))
    return missing


def test_every_results_path_the_docs_name_is_a_committed_file():
    tracked = _tracked()
    docs = [f for f in tracked if f.startswith("docs/") and f.endswith(".md")] + ["README.md", "experiments/README.md"]
    missing = [f"{doc}: {p}" for doc in docs
               for p in results_paths_missing((ROOT / doc).read_text(), tracked, doc == "experiments/README.md")]
    assert not missing, f"results the docs name that are not committed: {missing}"
    # the check itself finds what it should, and only that
    fake = ["experiments/results/s/a.json", "experiments/results/s/a.png", "experiments/results/p/x/hatd3_seed2/t.json"]
    text = ("`experiments/results/s/a.{json,png}`, `experiments/results/s/`, `experiments/results/p/<e>/hatd3_seedK/`,"
            " `experiments/results/s/b.json`, `experiments/results/s/a.{json,csv}`.")
    assert results_paths_missing(text, fake) == ["experiments/results/s/b.json", "experiments/results/s/a.{json,csv}"]
    assert results_paths_missing("see `results/s/a.json` and `results/q.json`", fake, True) == ["results/q.json"]
