"""The engine is generic: a toy algorithm family that only implements the protocol of
``pemjax.algorithms.base`` (no actor, critic, optimiser or rollout) trains through the same chunk
function, chunking, checkpoints, NaN guard and host loop as the on-policy family."""
import json

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pemjax.host import checkpoint as ckpt
from pemjax.algorithms import ACTION_SPACE, ALGOS
from pemjax.algorithms.base import Algorithm
from pemjax.config import load_config
from pemjax.host.guard import NonFiniteError
from pemjax.host.runner import run_training
from pemjax.train import CompiledChunks, Engine, chunk_plan, make_train


@flax.struct.dataclass
class CounterState:
    w: jax.Array          # the "parameters": one number per agent
    key: jax.Array
    iteration: jax.Array


class Counter:
    """Adds a random number to each agent's parameter every iteration; acts with zero actions.
    ``poison_at``: the iteration (1-based) after which the parameters are NaN."""
    steps_per_iteration = 7
    guarded = ("loss",)
    poison_at = 0

    def __init__(self, cfg, env):
        self.env, self.scale = env, cfg.onpolicy.entropy_coef   # a hyperparameter, so that sweeps show

    def init(self, key):
        return CounterState(w=jnp.zeros((self.env.num_agents,)), key=key, iteration=jnp.zeros((), jnp.int32))

    def iteration(self, state):
        key, k = jax.random.split(state.key)
        w = state.w + self.scale * jax.random.uniform(k, state.w.shape)
        it = state.iteration + 1
        w = jnp.where(it == self.poison_at, jnp.nan, w)
        return (state.replace(w=w, key=key, iteration=it),
                {"loss": jnp.sum(w), "w_per_agent": w})

    def policy(self, params, obs, avail):
        return jnp.zeros(obs.shape[:2] + (self.env.action_dim,))

    def policy_params(self, state):
        return state.w

    def export(self, state):
        return {"actor": state.w}


CFG = {"total_steps": 6 * 40, "num_envs": 4, "rollout_len": 10, "eval_every": 2, "eval_episodes": 3,
       "checkpoint_every": 2}


def _cfg(**over):
    return load_config("spread", "happo", {**CFG, **over})   # the algo name is ignored with family=


def test_the_families_satisfy_the_protocol():
    assert isinstance(Engine(_cfg(), family=Counter).algo, Algorithm)   # members present (names only)
    for algo in ALGOS:
        cont = ACTION_SPACE.get(algo, "continuous") == "continuous"
        cfg = load_config("spread", algo, {**CFG, "env_kwargs": {"continuous": cont}})
        assert isinstance(Engine(cfg).algo, Algorithm), algo


def test_make_train_runs_any_family_and_chunks_agree_with_one_chunk():
    cfg = _cfg()
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    out = jax.jit(jax.vmap(make_train(cfg, family=Counter)))(keys)
    met, ev = jax.device_get((out["metrics"], out["eval"]))
    np.testing.assert_array_equal(met["iteration"], [[1, 2, 3, 4, 5, 6]] * 2)
    np.testing.assert_array_equal(met["env_steps"], 7 * met["iteration"])
    np.testing.assert_array_equal(met["nonfinite_params"], 0)
    assert met["w_per_agent"].shape == (2, 6, 3)
    np.testing.assert_array_equal(ev["eval_iteration"], [[2, 4, 6]] * 2)
    np.testing.assert_array_equal(ev["env_steps"], [[14, 28, 42]] * 2)
    # zero actions on spread: every episode of both seeds' evaluations completes with a finite return
    np.testing.assert_array_equal(ev["eval_completed"], 1.0)
    assert np.all(np.isfinite(ev["eval_return"]))
    # the same run cut into chunks of 2 iterations (what the CLI does) gives the same numbers
    chunks = CompiledChunks(Engine(cfg, family=Counter))
    state, ids = chunks.init(keys), jnp.arange(2)
    parts = []
    for n_blocks, rem in chunk_plan(cfg):
        state, m, e = chunks.run(state, ids, n_blocks, rem)
        parts.append(jax.device_get(m))
    np.testing.assert_array_equal(np.concatenate([p["loss"] for p in parts], axis=1), met["loss"])
    np.testing.assert_array_equal(np.asarray(state.w), np.asarray(out["state"].w))
    assert len(chunks._compiled) == 1   # three chunks of one shape: one compile


def test_host_loop_writes_checkpoints_and_resumes_any_family(tmp_path):
    import shutil

    import flax.serialization

    cfg = _cfg(seeds=2)
    res = run_training(cfg, out_root=tmp_path / "runs", progress=False, plot=False, family=Counter)
    run = res["run_dir"]
    assert ckpt.valid_iterations(run / "checkpoints") == [4, 6]
    rows = (run / "metrics.jsonl").read_text().splitlines()
    assert len(rows) == 6 * 2 and '"w_per_agent": [' in rows[0]
    saved = flax.serialization.msgpack_restore((run / "params.msgpack").read_bytes())
    np.testing.assert_array_equal(saved["actor"], np.asarray(res["output"]["state"].w))
    assert res["summary"]["total_steps"] == 6 * 7 and res["summary"]["chunks"] == 3
    # resume from the checkpoint at iteration 4: the same final parameters and metrics, bitwise
    again = tmp_path / "again"
    shutil.copytree(run, again)
    shutil.rmtree(again / "checkpoints" / "6")
    (again / "checkpoints" / "6.manifest.json").unlink()
    res2 = run_training(cfg, progress=False, plot=False, resume=again, family=Counter)
    assert res2["summary"]["resumed_from_iteration"] == 4
    assert (again / "params.msgpack").read_bytes() == (run / "params.msgpack").read_bytes()
    assert (again / "metrics.jsonl").read_bytes() == (run / "metrics.jsonl").read_bytes()


def test_nan_guard_names_the_familys_guarded_metric():
    from pemjax.host.guard import check

    class Poisoned(Counter):
        poison_at = 3

    cfg = _cfg()
    out = jax.jit(jax.vmap(make_train(cfg, family=Poisoned)))(jax.random.split(jax.random.PRNGKey(0), 2))
    met = jax.device_get(out["metrics"])
    np.testing.assert_array_equal(met["nonfinite_params"][:, 2:], 3)   # 3 agents' parameters from iteration 3
    with pytest.raises(NonFiniteError, match="non-finite loss at iteration 3, seed 0"):
        check(met, Poisoned.guarded, None, None)


def test_a_sweep_trains_every_point_in_one_compile_and_resumes(tmp_path):
    """Three values of a hyperparameter x 2 seeds: one compiled chunk for all six runs; each point
    equals a separate run with that value (same seeds); the run directory keeps points apart and
    resumes from a checkpoint bitwise."""
    import shutil

    cfg = _cfg(seeds=2, sweep={"entropy_coef": [0.5, 1.0, 2.0]})
    assert cfg.num_runs == 6
    res = run_training(cfg, out_root=tmp_path / "runs", progress=False, plot=True, family=Counter)
    run, w = res["run_dir"], np.asarray(res["output"]["state"].w)          # [6 runs, 3 agents]
    for p, scale in enumerate((0.5, 1.0, 2.0)):
        alone = run_training(_cfg(seeds=2, entropy_coef=scale), out_root=None, progress=False, family=Counter)
        np.testing.assert_allclose(w[2 * p:2 * p + 2], np.asarray(alone["output"]["state"].w), rtol=1e-6)
    np.testing.assert_allclose(w[4:], 4 * w[:2], rtol=1e-6)   # same seeds: the increments scale with the value
    rows = [json.loads(l) for l in (run / "metrics.jsonl").read_text().splitlines()]
    assert sorted((r["iteration"], r["point"], r["seed"]) for r in rows) == \
        [(i, p, s) for i in range(1, 7) for p in range(3) for s in range(2)]
    summary = json.loads((run / "summary.json").read_text())
    assert [p["values"] for p in summary["sweep_points"]] == [{"entropy_coef": v} for v in (0.5, 1.0, 2.0)]
    assert "final_eval_return_mean" not in summary and summary["chunks"] == 3
    # resume from the checkpoint at iteration 4: bitwise the same files
    again = tmp_path / "again"
    shutil.copytree(run, again)
    shutil.rmtree(again / "checkpoints" / "6")
    (again / "checkpoints" / "6.manifest.json").unlink()
    run_training(cfg, progress=False, plot=False, resume=again, family=Counter)
    assert (again / "params.msgpack").read_bytes() == (run / "params.msgpack").read_bytes()
    assert (again / "metrics.jsonl").read_bytes() == (run / "metrics.jsonl").read_bytes()


def test_sweep_compiles_one_chunk_for_all_points():
    cfg = _cfg(seeds=2, sweep={"entropy_coef": [0.5, 1.0, 2.0]})
    chunks = CompiledChunks(Engine(cfg, family=Counter))
    keys = jnp.tile(jax.random.split(jax.random.PRNGKey(0), 2), (3, 1))
    state, ids = chunks.init(keys), jnp.arange(6)
    for n_blocks, rem in chunk_plan(cfg):
        state, _, _ = chunks.run(state, ids, n_blocks, rem)
    assert len(chunks._compiled) == 1 and np.asarray(state.w).shape == (6, 3)
