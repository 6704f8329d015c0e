"""Runs that survive (issue 5): SIGKILL + resume is bitwise identical to an uninterrupted run,
two processes give identical results, the NaN guard stops at the right iteration with the last
good checkpoint intact, damaged run directories give one-line errors, writes are atomic.

Training happens in subprocesses (a real SIGKILL needs its own process); one small config, whose
chunks all have one shape, so each process compiles one chunk. The kill chain shares a persistent
compilation cache of its own: the uninterrupted run and the kill chain compile independently, so
their agreeing bytes also show that two separate compilations give the same results.

Faults are injected through the extension points the host loop and the engine offer, never by
production code reading a test switch: the kill is an ``events`` callback of ``run_training``
(passed through ``pemjax.cli.main``) that SIGKILLs its own process, the NaN a ``wrap_step`` that
poisons one seed's actor parameters before one iteration."""
import json
import os
import shutil
import signal
import subprocess
from pathlib import Path

import numpy as np
import pytest

from conftest import start_cli
from pemjax.host import checkpoint as ckpt
from pemjax.host.atomic import atomic_write
from pemjax.cli import main as cli_main
from pemjax.host.metrics_log import MetricsLog

# happo: the sequential update draws a fresh agent permutation per iteration from the carried key,
# so resuming must restore the key exactly. 6 iterations = 3 chunks of 2 (one eval block each).
SMALL = {"num_envs": 4, "rollout_len": 10, "eval_every": 2, "eval_episodes": 2, "hidden": [16],
         "ppo_epoch": 2, "num_minibatch": 2, "critic_epoch": 1, "checkpoint_every": 2}
ARGS = ["train", "--env", "spread", "--algo", "pem_happo", "--seeds", "2", "--steps", "240", "--no-progress",
        *[f"--set={k}={json.dumps(v)}" for k, v in SMALL.items()]]


def _start(out: Path, cache: Path, *extra, kill: str = "", resume: Path = None, plot: bool = False):
    """Start one training process (``.communicate()`` waits for it)."""
    # XLA at its default optimisation level (tests/conftest.py lowers it for the rest of the suite):
    # determinism and bitwise resume are promises about production runs
    argv = (ARGS + ["--out", str(out)] + list(extra) + ([] if plot else ["--no-plot"])
            + (["--resume", str(resume)] if resume else []))
    return start_cli(argv, cache, kill=kill)


def _wait(proc, timeout: float = 900) -> subprocess.CompletedProcess:
    out, err = proc.communicate(timeout=timeout)
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def _train(*args, **kwargs) -> subprocess.CompletedProcess:
    return _wait(_start(*args, **kwargs))


def _only_run(root: Path) -> Path:
    (run,) = [p for p in root.iterdir() if p.is_dir()]
    return run


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("reliability")
    out = {}
    # two independent processes with separate compilation caches (each compiles on its own): "a",
    # uninterrupted, and the kill chain "k", whose later processes reuse its own cache
    # the kill chain: die after chunk 2's metrics but before its checkpoint; resume and die right
    # after the resumed process's first checkpoint; resume to the end. "a" and the chain's first
    # process share nothing, so they run at once (each compiles on its own, on its own core)
    k = tmp / "k"
    procs = _start(tmp / "a", tmp / "cache_a", plot=True), _start(k, tmp / "cache_k", kill="metrics:2")
    a, p = (_wait(q) for q in procs)
    assert a.returncode == 0, a.stderr[-3000:]
    out["a"], out["a_stdout"] = _only_run(tmp / "a"), a.stdout
    assert p.returncode == -signal.SIGKILL, (p.returncode, p.stderr[-3000:])
    run = _only_run(k)
    out["after_kill_1"] = {"checkpoints": ckpt.valid_iterations(run / "checkpoints"),
                           "metric_iters": sorted({json.loads(l)["iteration"] for l in
                                                   (run / "metrics.jsonl").read_text().splitlines()})}
    shutil.copytree(run, tmp / "snapshot")     # a killed run directory for the damage tests
    out["snapshot"] = tmp / "snapshot"
    p = _train(k, tmp / "cache_k", kill="checkpoint:1", resume=run)
    assert p.returncode == -signal.SIGKILL, (p.returncode, p.stderr[-3000:])
    out["after_kill_2"] = ckpt.valid_iterations(run / "checkpoints")
    p = _train(k, tmp / "cache_k", resume=run)
    assert p.returncode == 0, p.stderr[-3000:]
    out["resume_line"] = p.stdout.strip().splitlines()[-1]
    out["k"] = run
    return out


@pytest.mark.integration
def test_killed_twice_and_resumed_is_bitwise_identical(runs):
    # the first kill left metrics of iterations 1-4 but only the iteration-2 checkpoint
    assert runs["after_kill_1"] == {"checkpoints": [2], "metric_iters": [1, 2, 3, 4]}
    assert runs["after_kill_2"] == [2, 4]
    assert "resumed at iteration 4" in runs["resume_line"], runs["resume_line"]
    a, k = runs["a"], runs["k"]
    assert (a / "params.msgpack").read_bytes() == (k / "params.msgpack").read_bytes()
    # metrics: every (iteration, seed) exactly once, same values as the uninterrupted run
    rows = [json.loads(l) for l in (k / "metrics.jsonl").read_text().splitlines()]
    assert sorted((r["iteration"], r["seed"]) for r in rows) == [(i, s) for i in range(1, 7) for s in (0, 1)]
    assert (a / "metrics.jsonl").read_bytes() == (k / "metrics.jsonl").read_bytes()
    sa, sk = (json.loads((d / "summary.json").read_text()) for d in (a, k))
    assert sa["final_eval_return_per_seed"] == sk["final_eval_return_per_seed"]
    assert sk["resumed_from_iteration"] == 4 and sa["resumed_from_iteration"] == 0
    # checkpoints: the newest KEEP, each verifiable; the last holds the final state
    assert ckpt.valid_iterations(k / "checkpoints") == [4, 6]
    ckpt.verify(k / "checkpoints", 6)


@pytest.mark.integration
def test_two_processes_identical(runs):
    """Processes that compiled on their own (separate caches): the same config gives the same files
    (the kill chain's are its resumed end state, equal to the uninterrupted run's)."""
    a, b = runs["a"], runs["k"]
    assert (a / "params.msgpack").read_bytes() == (b / "params.msgpack").read_bytes()
    assert (a / "metrics.jsonl").read_bytes() == (b / "metrics.jsonl").read_bytes()
    for f in ("config.json",):
        assert (a / f).read_text() == (b / f).read_text()


@pytest.mark.integration
def test_cli_writes_run_directory(runs):
    """The uninterrupted CLI run: its last stdout line and every file of its run directory."""
    last = runs["a_stdout"].strip().splitlines()[-1]
    assert last.startswith("done: spread/pem_happo 2 seeds") and "final eval team return" in last
    run = runs["a"]
    assert run.name.endswith("_spread_pem_happo")
    for f in ("config.json", "metrics.jsonl", "summary.json", "params.msgpack", "curve.png"):
        assert (run / f).stat().st_size > 0, f
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["algo"] == "pem_happo" and cfg["pem"]["mode"] == "scalar" and cfg["total_steps"] == 240
    rows = [json.loads(l) for l in (run / "metrics.jsonl").read_text().splitlines()]
    assert sorted((r["iteration"], r["seed"]) for r in rows) == [(i, s) for i in range(1, 7) for s in (0, 1)]
    assert all(("eval_return" in r) == (r["iteration"] % 2 == 0) for r in rows)   # eval_every = 2
    s = json.loads((run / "summary.json").read_text())
    for k in ("env", "algo", "seeds", "total_steps", "final_eval_return_mean", "final_eval_return_std",
              "wall_time_s", "steps_per_second"):
        assert k in s, k
    assert s["seeds"] == 2 and s["total_steps"] == 240 and s["chunks"] == 3
    finals = [r["eval_return"] for r in rows if r["iteration"] == 6]
    assert s["final_eval_return_mean"] == pytest.approx(np.mean(finals), rel=1e-5)


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def _cli_error(argv, capsys) -> str:
    rc = cli_main(argv)
    assert rc == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    return err


def _largest_file(d: Path) -> Path:
    return max((p for p in d.rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)


@pytest.mark.integration
@pytest.mark.parametrize("damage,needle", [
    ("truncate", "corrupt"),
    ("flip", "corrupt"),
    ("delete_file", "incomplete"),
    ("manifest", "manifest"),
    ("metrics_garbled", "unreadable"),
    ("metrics_short", "does not hold every"),
])
def test_damaged_run_directory_one_line_error_nothing_changed(runs, tmp_path, capsys, damage, needle):
    run = _copy(runs["snapshot"], tmp_path / "run")
    c = run / "checkpoints"
    if damage == "truncate":
        f = _largest_file(c / "2")
        f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    elif damage == "flip":
        f = _largest_file(c / "2")
        data = bytearray(f.read_bytes())
        data[len(data) // 2] ^= 0xFF
        f.write_bytes(bytes(data))
    elif damage == "delete_file":
        _largest_file(c / "2").unlink()
    elif damage == "manifest":
        (c / "2.manifest.json").write_text("{not json")
    elif damage == "metrics_garbled":   # a line in the middle, not a torn last one: damage
        lines = (run / "metrics.jsonl").read_text().splitlines(keepends=True)
        (run / "metrics.jsonl").write_text("".join(lines[:1] + ['{"iteration": 1, "se\n'] + lines[2:]))
    elif damage == "metrics_short":
        lines = (run / "metrics.jsonl").read_text().splitlines(keepends=True)
        (run / "metrics.jsonl").write_text("".join(lines[:1]))
    before = {p: p.read_bytes() for p in run.rglob("*") if p.is_file()}
    err = _cli_error(["train", "--resume", str(run), "--no-progress"], capsys)
    assert needle in err, err
    after = {p: p.read_bytes() for p in run.rglob("*") if p.is_file()}
    assert before == after   # nothing rewritten, nothing created


@pytest.mark.integration
@pytest.mark.parametrize("extra,needle", [
    (["--steps", "400"], "total_steps=400 differs"),
    (["--algo", "happo"], "algo='happo' differs"),
    (["--env", "reference"], "env='reference' differs"),
    (["--set", "pem.beta=0.5"], "pem.beta=0.5 differs"),
    (["--seeds", "3"], "seeds=3 differs"),
])
def test_resume_with_different_config_refused(runs, tmp_path, capsys, extra, needle):
    run = _copy(runs["snapshot"], tmp_path / "run")
    before = {p: p.read_bytes() for p in run.rglob("*") if p.is_file()}
    err = _cli_error(["train", "--resume", str(run), "--no-progress", *extra], capsys)
    assert needle in err, err
    assert before == {p: p.read_bytes() for p in run.rglob("*") if p.is_file()}


@pytest.mark.integration
def test_resume_agreeing_options_are_accepted_and_missing_dir_refused(runs, tmp_path, capsys):
    run = _copy(runs["snapshot"], tmp_path / "run")
    rc = cli_main(["train", "--resume", str(run), "--steps", "240", "--seeds", "2", "--print-config"])
    assert rc == 0 and json.loads(capsys.readouterr().out)["total_steps"] == 240
    err = _cli_error(["train", "--resume", str(tmp_path / "nope"), "--no-progress"], capsys)
    assert "does not exist" in err and not (tmp_path / "nope").exists()


def _nan_actor_before(iteration: int, seed: int):
    """A ``wrap_step``: seed ``seed``'s actor parameters become NaN just before iteration
    ``iteration`` (1-based), so that iteration's rollout, losses and gradients are NaN."""
    import jax
    import jax.numpy as jnp

    def wrap(step):
        def poisoned(state, seed_index):
            hit = jnp.logical_and(state.iteration + 1 == iteration, seed_index == seed)
            bad = jax.tree_util.tree_map(lambda p: jnp.where(hit, jnp.nan, p), state.actor_params)
            return step(state.replace(actor_params=bad), seed_index)
        return poisoned
    return wrap


def test_nan_guard_stops_at_injected_iteration_last_checkpoint_intact(tmp_path, capsys):
    # NaN actor parameters at iteration 3 for seed 1: losses and gradients become NaN in chunk 2
    rc = cli_main(ARGS + ["--out", str(tmp_path)], wrap_step=_nan_actor_before(3, seed=1))
    err = capsys.readouterr().err.strip()
    assert rc == 3, err
    assert len(err.splitlines()) == 1 and "non-finite actor_objective at iteration 3, seed 1" in err, err
    run = _only_run(tmp_path)
    assert ckpt.valid_iterations(run / "checkpoints") == [2]
    assert str(run / "checkpoints" / "2") in err
    rows = [json.loads(l) for l in (run / "metrics.jsonl").read_text().splitlines()]
    assert sorted((r["iteration"], r["seed"]) for r in rows) == [(i, s) for i in (1, 2) for s in (0, 1)]
    assert not (run / "summary.json").exists() and not (run / "params.msgpack").exists()
    # the last good checkpoint loads, holds iteration 2 and finite parameters
    import jax

    from pemjax.config import config_from_dict
    from pemjax.train import CompiledChunks, Engine
    cfg = config_from_dict(json.loads((run / "config.json").read_text()))
    ch = CompiledChunks(Engine(cfg))
    target = ckpt.abstract_like(jax.eval_shape(ch.init, jax.random.split(jax.random.PRNGKey(0), 2)))
    ts, meta = ckpt.restore(run / "checkpoints", 2, target)
    assert meta["iteration"] == 2 and np.asarray(ts.iteration).tolist() == [2, 2]
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree_util.tree_leaves(ts.actor_params))


def test_atomic_write_crash_leaves_old_file(tmp_path, monkeypatch):
    f = tmp_path / "summary.json"
    atomic_write(f, "old")

    def crash(*a, **k):
        raise OSError("simulated crash before rename")
    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(OSError):
        atomic_write(f, "new" * 1000)
    assert f.read_text() == "old"


def test_metrics_are_appended_in_place_and_a_torn_last_line_is_dropped_on_resume(tmp_path):
    path = tmp_path / "metrics.jsonl"
    log = MetricsLog(path, seeds=1)
    chunk = lambda i: ({"iteration": np.array([[i, i + 1]]), "critic_loss": np.array([[0.5, 0.25]])},
                       {"eval_iteration": np.array([[i + 1]]), "eval_return": np.array([[-50.0 + i]]),
                        "env_steps": np.array([[40 * (i + 1)]])})
    log.append(*chunk(1))
    inode, first = path.stat().st_ino, path.read_bytes()
    log.append(*chunk(3))
    assert path.stat().st_ino == inode and path.read_bytes().startswith(first)   # appended, not rewritten
    assert [json.loads(l)["iteration"] for l in path.read_text().splitlines()] == [1, 2, 3, 4]
    # a crash in the middle of chunk 5's append (its checkpoint never written): a torn last line
    with open(path, "a") as f:
        f.write('{"critic_loss": 0.1, "iteration": 5, "se')
    again = MetricsLog(path, seeds=1, start=4)
    assert [json.loads(l)["iteration"] for l in path.read_text().splitlines()] == [1, 2, 3, 4]
    assert path.read_text().endswith("\n") and sorted(again.evals) == [2, 4]
    # resuming from chunk 1's checkpoint cuts the file back to it
    MetricsLog(path, seeds=1, start=2)
    assert path.read_bytes() == first
    # a torn line anywhere but last, or a last line with its newline that does not parse, is damage
    path.write_bytes(first + b'{"iteration": 3, "se\n')
    with pytest.raises(ckpt.CheckpointError, match="line 3 is unreadable"):
        MetricsLog(path, seeds=1, start=2)


def test_checkpoint_crash_before_manifest_keeps_previous(tmp_path, monkeypatch):
    import jax.numpy as jnp
    state = {"w": jnp.arange(6.0).reshape(2, 3), "k": jnp.zeros((2,), jnp.uint32)}
    ckpt.save(tmp_path, 2, state, {"note": "first"})
    real = ckpt.write_json
    monkeypatch.setattr(ckpt, "write_json", lambda *a, **k: (_ for _ in ()).throw(OSError("crash")))
    with pytest.raises(OSError):
        ckpt.save(tmp_path, 4, {"w": state["w"] + 1, "k": state["k"]}, {})
    assert (tmp_path / "4").is_dir() and ckpt.latest(tmp_path) == 2   # no manifest: does not count
    got, meta = ckpt.restore(tmp_path, 2, ckpt.abstract_like(state))
    np.testing.assert_array_equal(np.asarray(got["w"]), np.asarray(state["w"]))
    assert meta == {"note": "first", "iteration": 2}
    monkeypatch.setattr(ckpt, "write_json", real)
    ckpt.save(tmp_path, 4, {"w": state["w"] + 1, "k": state["k"]}, {})   # the leftover is replaced
    assert ckpt.valid_iterations(tmp_path) == [2, 4]
    got, _ = ckpt.restore(tmp_path, 4, ckpt.abstract_like(state))
    np.testing.assert_array_equal(np.asarray(got["w"]), np.asarray(state["w"]) + 1)
    ckpt.save(tmp_path, 6, state, {})
    assert ckpt.valid_iterations(tmp_path) == [4, 6] and not (tmp_path / "2").exists()
    # a checkpoint of another run's shapes is refused with a one-line error
    with pytest.raises(ckpt.CheckpointError, match="does not match"):
        ckpt.restore(tmp_path, 6, ckpt.abstract_like({"w": jnp.zeros((3, 3)), "k": state["k"]}))


@pytest.mark.integration
def test_resuming_a_finished_run_changes_nothing(runs, tmp_path, capsys):
    run = _copy(runs["k"], tmp_path / "done")
    params = (run / "params.msgpack").read_bytes()
    metrics = (run / "metrics.jsonl").read_bytes()
    assert cli_main(["train", "--resume", str(run), "--no-progress", "--no-plot"]) == 0
    assert "no steps left to run" in capsys.readouterr().out.strip().splitlines()[-1]
    assert (run / "params.msgpack").read_bytes() == params and (run / "metrics.jsonl").read_bytes() == metrics
