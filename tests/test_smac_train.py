"""The StarCraft-like maps through the trainer: per-step legal-action masks reach sampling,
log-probs, entropies (hence PEM), the HAPPO update and evaluation; environments without them
are untouched; baselines, PettingZoo adapter and configs.

References are numpy: a masked softmax over the legal actions only.
"""
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from conftest import assert_iteration_traces
from envs.smac.baselines import main as baselines_main, run_episodes, wilson
from envs.wrappers import wrap_for_training
from pemjax.algorithms import algos_for
from pemjax.config import load_config
from pemjax.core.rollout import rollout
from pemjax.train import Engine, make_env

MAPS = ("protoss_5v5", "terran_5v5")
TINY = {"total_steps": 64, "num_envs": 4, "rollout_len": 8, "eval_every": 2, "eval_episodes": 4,
        "hidden": [16], "ppo_epoch": 1, "num_minibatch": 1, "critic_epoch": 1}


def _log_softmax_legal(logits, legal):
    z = np.where(legal, logits, -np.inf)
    z = z - z.max(-1, keepdims=True)
    return np.where(legal, z - np.log(np.exp(z).sum(-1, keepdims=True)), -np.inf)


# ---- configs ----------------------------------------------------------------------------------
@pytest.mark.parametrize("env", MAPS)
def test_every_discrete_algorithm_resolves_and_the_map_reports_masks(env):
    e = make_env(load_config(env, "happo"))
    assert not e.continuous and hasattr(e, "avail_actions")
    for algo in algos_for(False):
        cfg = load_config(env, algo)
        # HARL's [64, 64] for the on-policy family; PyMARL's one 64-wide layer (before its GRU) for DDQN / QMIX
        assert cfg.env == env and cfg.hidden == ((64,) if algo in ("ddqn", "qmix") else (64, 64)), algo


def test_spread_has_no_per_step_masks_and_its_rollout_carries_none():
    """An env without ``avail_actions``: the rollout's ``Transition.avail`` is None, so nothing of
    the masked path is traced (results are bitwise those of before the masks existed)."""
    cfg = load_config("spread", "happo", TINY)
    algo = Engine(cfg).algo
    ts = jax.eval_shape(algo.init, jax.random.PRNGKey(0))
    env = algo.env
    assert not hasattr(env, "avail_actions")
    _, _, traj = jax.eval_shape(lambda s: rollout(env, algo.actors, algo.critic, s.actor_params, s.critic_params,
                                                  s.env_state, s.obs, s.key, 4, "mean"), ts)
    assert traj.avail is None


# ---- masks in sampling, log-probs, entropies, the update and evaluation ------------------------
@pytest.fixture(scope="module")
def terran_batch():
    """A 24-step rollout of 4 terran envs under a random-initialised HAPPO actor, and the pieces to
    recompute its distributions."""
    cfg = load_config("terran_5v5", "pem_happo", TINY)
    algo = Engine(cfg).algo
    ts = algo.init(jax.random.PRNGKey(3))
    run = jax.jit(lambda s: rollout(algo.env, algo.actors, algo.critic, s.actor_params, s.critic_params,
                                    s.env_state, s.obs, s.key, 24, "mean"))
    _, _, traj = run(ts)
    return algo, ts, jax.device_get(traj)


def test_rollout_samples_only_legal_actions_with_masked_log_probs(terran_batch):
    algo, ts, traj = terran_batch
    avail, action = np.asarray(traj.avail), np.asarray(traj.action)
    assert avail.shape == (24, 4, 5, algo.env.n_actions)
    assert np.all(np.take_along_axis(avail, action[..., None], -1))       # every sampled action legal
    assert np.any(avail.sum(-1) < avail.shape[-1] - 1)                    # the masks do bite
    logits, _ = algo.actors.apply_all(ts.actor_params, jnp.asarray(traj.obs.reshape(-1, 5, traj.obs.shape[-1])))
    ref = _log_softmax_legal(np.asarray(logits, np.float64), avail.reshape(-1, 5, avail.shape[-1]))
    ref = np.take_along_axis(ref, action.reshape(-1, 5)[..., None], -1)[..., 0]
    np.testing.assert_allclose(np.asarray(traj.log_prob).reshape(-1, 5), ref, rtol=1e-4, atol=1e-5)


def test_happo_update_entropy_and_deterministic_policy_use_the_legal_actions(terran_batch):
    """One epoch of one minibatch: each agent's first gradient step sees the initial parameters, so
    the update's per-agent entropy is the masked entropy of the initial policy (numpy), not the
    entropy over all actions; the evaluation policy's argmax is legal."""
    algo, ts, traj = terran_batch
    flat = lambda x: jnp.asarray(np.asarray(x).reshape((-1,) + np.asarray(x).shape[2:]))
    obs, avail = flat(traj.obs), np.asarray(traj.avail).reshape(-1, 5, algo.env.n_actions)
    adv = jnp.asarray(np.random.default_rng(0).normal(size=obs.shape[0]), jnp.float32)
    upd = algo.actor_update
    _, _, _, met = jax.jit(upd.sequential)(jax.random.PRNGKey(0), ts.actor_params, ts.actor_opt, ts.pem, obs,
                                           flat(traj.action), flat(traj.log_prob), adv, avail=jnp.asarray(avail))
    logits = np.asarray(algo.actors.apply_all(ts.actor_params, obs)[0], np.float64)
    logp = _log_softmax_legal(logits, avail)
    ent = -np.where(avail, np.exp(logp) * np.where(avail, logp, 0.0), 0.0).sum(-1).mean(0)      # [N]
    np.testing.assert_allclose(np.asarray(met["entropy_per_agent"]), ent, rtol=1e-4)
    full = _log_softmax_legal(logits, np.ones_like(avail))
    assert not np.allclose(ent, -(np.exp(full) * full).sum(-1).mean(0), rtol=1e-3)
    greedy = np.asarray(algo.policy(ts.actor_params, obs, jnp.asarray(avail)))
    assert np.all(np.take_along_axis(avail, greedy[..., None], -1))
    np.testing.assert_array_equal(greedy, np.argmax(np.where(avail, logits, -np.inf), -1))


@pytest.mark.parametrize("algo", ("mappo", "hatrpo", "qmix"))
def test_other_families_trace_with_the_masks(algo):
    cfg = load_config("terran_5v5", algo, {**TINY, "train_interval": 4, "buffer_size": 64, "replay_batch_size": 8}
                      if algo == "qmix" else TINY)
    assert_iteration_traces(cfg, 5, 96)


def test_qmix_targets_use_the_next_states_legal_actions():
    """The off-policy buffer stores the next state's legal actions; the double-Q target's argmax
    never picks an illegal action there (checked on a sampled batch against numpy)."""
    over = {**TINY, "train_interval": 8, "buffer_size": 64, "replay_batch_size": 16, "warmup_steps": 0}
    cfg = load_config("terran_5v5", "qmix", over)
    algo = Engine(cfg).algo
    st = jax.jit(algo.init)(jax.random.PRNGKey(0))
    st, _ = jax.jit(algo.iteration)(st)
    batch = jax.device_get(algo.buffer.sample(st.buffer, jax.random.PRNGKey(1)).experience)
    nxt = np.asarray(batch["next_avail"])
    assert nxt.shape == (16, 5, algo.env.n_actions) and np.all(nxt.any(-1))
    q = algo.learner.values(st.learner["params"]["q"], jnp.asarray(batch["next_obs"]), jnp.asarray(nxt))
    a = np.asarray(jnp.argmax(q, -1))
    assert np.all(np.take_along_axis(nxt, a[..., None], -1))
    raw = np.asarray(algo.learner.q_net.apply_all(st.learner["params"]["q"], jnp.asarray(batch["next_obs"])))
    np.testing.assert_array_equal(a, np.argmax(np.where(nxt, raw, -np.inf), -1))


# ---- environment-level: wrappers, PettingZoo, baselines ---------------------------------------
def test_wrappers_forward_avail_actions_and_report_wins():
    env = wrap_for_training(envs.make("terran_5v5"))
    obs, st = jax.jit(env.reset)(jax.random.PRNGKey(0))
    np.testing.assert_array_equal(np.asarray(jax.jit(env.avail_actions)(st)),
                                  np.asarray(jax.jit(env.unwrapped.avail_actions)(env.unwrap_state(st))))
    info = jax.eval_shape(lambda s: env.step(jax.random.PRNGKey(1), s, jnp.ones(5, jnp.int32))[-1], st)
    assert info["final_avail"].shape == (5, env.n_actions) and info["episode_won"].dtype == bool


@pytest.mark.parametrize("env", MAPS)
def test_pettingzoo_api_with_action_masks(env):
    from pettingzoo.test import parallel_api_test
    pz = envs.to_pettingzoo(envs.make(env), seed=0)
    parallel_api_test(pz, num_cycles=60)
    _, infos = pz.reset(seed=1)
    for agent, info in infos.items():
        mask = info["action_mask"]
        assert mask.dtype == np.int8 and mask.shape == (pz.action_space(agent).n,) and mask[1] == 1 and mask[0] == 0


@pytest.mark.parametrize("env", MAPS)
def test_random_legal_policy_almost_never_wins(env):
    e = envs.make(env)
    out = jax.device_get(jax.jit(lambda k: run_episodes(e, "random", k))(jax.random.split(jax.random.PRNGKey(0), 64)))
    assert np.mean(out["won"]) < 0.1 and np.all(out["done"])
    assert np.all(np.asarray(out["return"]) <= 20.0 + 1e-4)


@pytest.mark.slow
@pytest.mark.parametrize("env", MAPS)
def test_mirror_match_is_balanced_and_focus_fire_beats_the_opponent(env):
    """512 episodes each: the script against itself wins 40-60% (Wilson interval inside), the
    focus-fire policy wins more often than it loses."""
    e = envs.make(env)
    keys = jax.random.split(jax.random.PRNGKey(0), 512)
    mirror = jax.device_get(jax.jit(lambda k: run_episodes(e, "mirror", k))(keys))
    lo, hi = wilson(int(np.sum(mirror["won"])), 512)
    assert 0.4 <= np.mean(mirror["won"]) <= 0.6, (lo, hi)
    ff = jax.device_get(jax.jit(lambda k: run_episodes(e, "focus_fire", k))(keys))
    assert np.mean(ff["won"]) > np.mean(ff["lost"]), (np.mean(ff["won"]), np.mean(ff["lost"]))


def test_baselines_cli_prints_each_policy_and_refuses_bad_input(capsys):
    assert baselines_main(["--env", "terran_5v5", "--episodes", "4", "--policies", "random"]) == 0
    out = capsys.readouterr().out
    assert "terran_5v5: 4 episodes" in out and "random" in out and "win rate" in out
    for argv, needle in ((["--episodes", "0"], ">= 1"), (["--policies", "greedy"], "unknown greedy")):
        with pytest.raises(SystemExit) as exc:
            baselines_main(argv)
        assert exc.value.code == 2 and needle in capsys.readouterr().err


@pytest.mark.integration   # a whole study script end to end, resumed: the integration suite
def test_smac_table2_tiny_run_resume_and_pem_comparison(tmp_path, monkeypatch, capsys):
    """The study end to end on terran (PEM+HAPPO, 2 seeds, 2 iterations, tiny networks: one compile):
    SMAC-scale returns (team return / 5) and win rates per seed, the table with the paper's figures,
    the figure, --resume keeping finished cells; the run's summary carries the win rate and every
    logged loss and PEM term is finite. (The PEM comparison is _study.pem_comparisons, tested with
    mpe_table1.)"""
    import importlib.util
    from pathlib import Path
    path = Path(__file__).resolve().parents[1] / "experiments" / "smac_table2.py"
    spec = importlib.util.spec_from_file_location("smac_table2", path)
    t2 = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(t2)
    real = t2.config_for

    def tiny(env, algo, steps, seeds):
        return real(env, algo, steps, seeds).replace(num_envs=2, rollout_len=8, hidden=(8,), eval_episodes=2,
                                                     eval_every=1)

    monkeypatch.setattr(t2, "config_for", tiny)
    argv = ["--steps", "32", "--seeds", "2", "--envs", "terran_5v5", "--algos", "pem_happo",
            "--out", str(tmp_path / "res"), "--runs", str(tmp_path / "runs"), "--no-progress"]
    assert t2.main(argv) == 0
    res = json.loads((tmp_path / "res" / "smac_table2.json").read_text())
    assert res["complete"] and len(res["runs"]) == 1 and res["pem_comparisons"] == []
    for row in res["runs"]:
        ret, team = np.asarray(row["curve_smac_return"]), np.asarray(row["curve_eval_return"])
        win = np.asarray(row["curve_eval_win_rate"])
        assert ret.shape == win.shape == (2, 2) and np.allclose(ret * 5, team) and np.all((ret >= 0) & (ret <= 20))
        assert np.all((win >= 0) & (win <= 1)) and row["stats"]["final"] == pytest.approx(ret[:, -1].mean())
        summary = json.loads((Path(row["run_dir"]) / "summary.json").read_text())
        assert summary["final_eval_win_rate_mean"] == pytest.approx(win[:, -1].mean(), abs=1e-6)
        logged = [json.loads(l) for l in (Path(row["run_dir"]) / "metrics.jsonl").read_text().splitlines()]
        assert all(np.isfinite(r[k]) for r in logged for k in ("actor_objective", "critic_loss", "pem_term"))
    out = capsys.readouterr().out
    assert "| terran_5v5 | PEM+HAPPO | 2 |" in out and "13.20 / 13.14 / 2.15" in out
    assert (tmp_path / "res" / "smac_table2.png").stat().st_size > 0
    monkeypatch.setattr(t2._study, "train_row", lambda *a, **k: pytest.fail("--resume retrained a finished cell"))
    assert t2.main(argv + ["--resume"]) == 0
    with pytest.raises(SystemExit):
        t2.main(["--envs", "zerg_5v5"])
    assert "zerg_5v5" in capsys.readouterr().err
