"""SAR through the whole trainer: configs resolve, training runs for every algorithm family,
and padding heterogeneous agents changes nothing.

Padding checks go through the trainer's own ``ActorSet`` / ``ActorUpdate`` (built by the
on-policy family ``Engine(cfg).algo`` from the real SAR masks) and compare against a float64 numpy forward pass that sees only each
agent's *unpadded* slice: its real observation entries (plus the one-hot id on MAPPO's shared
path), its real action dimensions / valid actions. Garbage written into padded observation and
action entries must leave log-probs, entropies, the HAPPO factor M, the PEM state and term and
the updated parameters bitwise unchanged.
"""
import dataclasses
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pemjax.algorithms.losses import happo_actor_objective
from conftest import assert_iteration_traces
from pemjax.algorithms import algos_for, family_of
from pemjax.config import load_config
from pemjax.train import Engine, make_env

SAR_ENVS = ("sar", "sar_discrete")
# tiny network and batch, 2 iterations = one evaluation block (no remainder block to compile);
# the eval scan still plays whole 200-step episodes
TINY = {"total_steps": 32, "num_envs": 2, "rollout_len": 8, "eval_every": 2, "eval_episodes": 3,
        "hidden": [16], "ppo_epoch": 2, "num_minibatch": 2, "critic_epoch": 1}


# ---- configuration ---------------------------------------------------------------------------
@pytest.mark.parametrize("env", ("sar", "sar_discrete", "sar_swarm"))
def test_every_algorithm_resolves_a_valid_config(env):
    for algo in algos_for(make_env(load_config(env, "happo")).continuous):
        cfg = load_config(env, algo)
        assert cfg.env == env and cfg.algo == algo
        assert cfg.pem.mode == ("scalar" if algo.startswith("pem_") else "off")


def test_sar_variants_inherit_the_sar_file():
    """sar_discrete / sar_swarm differ from sar only where their own file says so."""
    import tomllib
    from pemjax.config import CONFIG_DIR
    base = load_config("sar", "pem_happo").to_dict()
    for env in ("sar_discrete", "sar_swarm"):
        path = CONFIG_DIR / f"{env}.toml"
        own = tomllib.loads(path.read_text()) if path.exists() else {}
        own.pop("extends", None)
        got = load_config(env, "pem_happo").to_dict()
        diff = {k for k in got if got[k] != base[k]}
        assert diff - {"env"} <= set(own), (env, diff)


def test_extending_files_merge_tables_key_by_key():
    """sar_discrete's own [algo.qmix] keeps sar's [algo.qmix] keys it does not set; env_kwargs come
    from sar; its actor_lr applies to the on-policy algorithms only where not overridden."""
    from pemjax.config import env_defaults
    disc_q = load_config("sar_discrete", "qmix")
    assert disc_q.offpolicy.buffer_size == env_defaults("sar")["algo"]["qmix"]["offpolicy"]["buffer_size"] == 200_000
    assert disc_q.checkpoint_every == 500
    assert disc_q.actor_lr == 5e-4 and load_config("sar_discrete", "pem_mappo").actor_lr == 4e-3
    assert load_config("sar_discrete", "happo").env_kwargs == load_config("sar", "happo").env_kwargs
    # an env_kwargs override sets its keywords and keeps the file's others (as pem.* does)
    one = load_config("sar", "happo", {"env_kwargs": {"victim_order": "fixed"}}).env_kwargs
    assert one == {**load_config("sar", "happo").env_kwargs, "victim_order": "fixed"}


# ---- training through the real trainer -------------------------------------------------------
def _check_eval(ev, cfg, n_victims=6):
    norm = np.asarray(ev["eval_normalized_return"])
    assert np.all(np.isfinite(norm)) and np.all((norm >= 0) & (norm <= 1)), norm
    np.testing.assert_array_equal(np.asarray(ev["eval_completed"]), 1.0)  # 200-step eval scan ends them all
    # each episode scores rescued / n_victims, so the mean over episodes x episodes x victims is a whole number
    counts = norm * cfg.eval_episodes * n_victims
    np.testing.assert_allclose(counts, np.round(counts), atol=1e-3)
    assert np.all(np.isfinite(np.asarray(ev["eval_return"])))
    # the env's diagnostics: every rescued victim was reached, every reached one detected
    reached, detected = np.asarray(ev["eval_reached_fraction"]), np.asarray(ev["eval_detected_fraction"])
    assert np.all(norm <= reached + 1e-6) and np.all(reached <= detected + 1e-6) and np.all(detected <= 1.0)
    assert np.all(np.asarray(ev["eval_collisions"]) >= 0) and np.all(np.asarray(ev["eval_obstacle_hits"]) >= 0)


@pytest.mark.parametrize("env,algo", [("sar", "pem_happo"), pytest.param("sar_discrete", "pem_mappo",
                                                                          marks=pytest.mark.slow)])
def test_run_training_on_sar(env, algo, tmp_path):
    from pemjax.host.runner import run_training
    # checkpoint_every=0: one chunk, no checkpoints (the runner's own tests cover those)
    cfg = load_config(env, algo, {**TINY, "seeds": 2, "checkpoint_every": 0})
    res = run_training(cfg, out_root=tmp_path, progress=False, plot=False)
    out, s = res["output"], res["summary"]
    met = out["metrics"]
    assert np.asarray(met["iteration"]).shape == (2, cfg.num_iterations)
    for k in ("critic_loss", "actor_objective", "entropy", "pem_term", "actor_grad_norm", "approx_kl"):
        assert np.all(np.isfinite(np.asarray(met[k]))), k
    np.testing.assert_array_equal(np.asarray(met["entropy_per_agent"]).shape, (2, cfg.num_iterations, 4))
    _check_eval(out["eval"], cfg)
    assert 0.0 <= s["final_eval_normalized_return_mean"] <= 1.0
    rows = [json.loads(l) for l in (res["run_dir"] / "metrics.jsonl").read_text().splitlines()]
    finals = [r["eval_normalized_return"] for r in rows if r["iteration"] == cfg.num_iterations]
    assert len(finals) == 2
    assert s["final_eval_normalized_return_mean"] == pytest.approx(np.mean(finals), abs=1e-6)


@pytest.mark.parametrize("env", ("sar_discrete", pytest.param("sar", marks=pytest.mark.slow),
                                 pytest.param("sar_swarm", marks=pytest.mark.slow)))
def test_every_algorithm_traces_on_sar(env):
    """The cheap path for the algorithms the runs above do not compile: a training iteration
    (rollout, GAE, actor and critic updates) traces for every algorithm, with per-agent shapes."""
    n_agents = 16 if env == "sar_swarm" else 4
    env_obj = make_env(load_config(env, "happo"))
    # tracing is slowish: every on-policy algorithm and one per off-policy learner kind
    off = ("hatd3", "masac") if env_obj.continuous else ("qmix",)
    for algo in (*algos_for(env_obj.continuous, "onpolicy"), *off):
        over = {**TINY, "buffer_size": 64, "replay_batch_size": 8} if family_of(algo) == "offpolicy" else TINY
        assert_iteration_traces(load_config(env, algo, over), n_agents, env_obj.obs_dim)


@pytest.mark.slow
@pytest.mark.parametrize("env", SAR_ENVS)
@pytest.mark.parametrize("algo", algos_for(True, "onpolicy"))
def test_cli_trains_every_algorithm_on_sar(env, algo, tmp_path, capsys):
    """``make train ENV=sar ALGO=...`` path: the CLI, every on-policy algorithm, a tiny budget (the
    off-policy family's CLI path is tested on spread in test_offpolicy.py)."""
    from pemjax.cli import main as cli_main
    over = [f"--set={k}={json.dumps(v)}" for k, v in TINY.items() if k != "total_steps"]
    rc = cli_main(["train", "--env", env, "--algo", algo, "--seeds", "2", "--steps", "32",
                   "--out", str(tmp_path), "--no-progress", "--no-plot", *over])
    assert rc == 0
    (run,) = list(tmp_path.iterdir())
    s = json.loads((run / "summary.json").read_text())
    assert 0.0 <= s["final_eval_normalized_return_mean"] <= 1.0


# ---- padding changes nothing ------------------------------------------------------------------
def _layer_norm(x, scale, bias, eps=1e-5):
    mu = x.mean(-1, keepdims=True)
    var = ((x - mu) ** 2).mean(-1, keepdims=True)
    return (x - mu) / np.sqrt(var + eps) * scale + bias


def _np_actor(params, x, in_idx, act_idx, cfg):
    """float64 forward pass of one agent's actor on its unpadded input ``x [B, len(in_idx)]``:
    only the real input rows of the first layer and the real action columns of the head."""
    p = jax.tree_util.tree_map(lambda v: np.asarray(v, np.float64), params)["params"]
    h = _layer_norm(x, p["MaskedLayerNorm_0"]["scale"][in_idx], p["MaskedLayerNorm_0"]["bias"][in_idx])
    for j in range(len(cfg.hidden)):
        k = p["MLP_0"][f"Dense_{j}"]["kernel"]
        h = h @ (k[in_idx] if j == 0 else k) + p["MLP_0"][f"Dense_{j}"]["bias"]
        h = np.maximum(h, 0.0) if cfg.activation == "relu" else np.tanh(h)
        h = _layer_norm(h, p["MLP_0"][f"LayerNorm_{j}"]["scale"], p["MLP_0"][f"LayerNorm_{j}"]["bias"])
    out = h @ p["Dense_0"]["kernel"][:, act_idx] + p["Dense_0"]["bias"][act_idx]
    if "log_std" not in p:
        return out, None
    std = cfg.onpolicy.std_y_coef / (1.0 + np.exp(-p["log_std"][act_idx] / cfg.onpolicy.std_x_coef))
    return out, np.broadcast_to(std, out.shape)


def _np_logp_entropy(out, std, a):
    """Closed-form log-prob of ``a`` and entropy: diagonal Gaussian over the given dims, or a
    categorical over the given logits."""
    if std is not None:
        z = (a - out) / std
        lp = np.sum(-0.5 * z * z - np.log(std) - 0.5 * math.log(2 * math.pi), -1)
        return lp, np.sum(0.5 + 0.5 * math.log(2 * math.pi) + np.log(std), -1)
    logp = out - out.max(-1, keepdims=True)
    logp = logp - np.log(np.exp(logp).sum(-1, keepdims=True))
    return logp[np.arange(len(a)), a], -np.sum(np.exp(logp) * logp, -1)


def _agent_slice(tr, agent, obs, params):
    """Reference inputs of ``agent``: its unpadded observation (plus its one-hot id when the actor
    is shared), its parameters, and the indices of its real inputs and actions."""
    env, actors = tr.env, tr.actors
    d, n = env.obs_dims[agent], env.num_agents
    x = np.asarray(obs[:, agent, :d], np.float64)
    in_idx = np.arange(d)
    if actors.shared:
        x = np.concatenate([x, np.broadcast_to(np.eye(n)[agent], (len(x), n))], 1)
        in_idx = np.concatenate([in_idx, env.obs_dim + np.arange(n)])
        p = params
    else:
        p = jax.tree_util.tree_map(lambda v: v[agent], params)
    return x, p, in_idx, np.arange(env.action_dims[agent])


def _batch(tr, key, b):
    """``b`` padded observations: random numbers in each agent's real entries, zeros elsewhere
    (what the env's zero padding gives; no env compile needed)."""
    x = jax.random.normal(key, (b, tr.env.num_agents, tr.env.obs_dim))
    return x * jnp.asarray(tr.actors.obs_mask)


def _garbage(rng, x, mask):
    """``x`` with large finite garbage in every entry where ``mask`` is False (|garbage| < 1e7:
    see test_padding_with_huge_or_nonfinite_garbage for larger values)."""
    junk = rng.normal(size=x.shape) * 1e3 + rng.choice([-1e6, 0.0, 3.0, 1e6], size=x.shape)
    return jnp.asarray(np.where(mask, np.asarray(x), junk.astype(np.float32)))


def _trainer(env, algo, **over):
    return Engine(load_config(env, algo, {"hidden": [16, 16], "ppo_epoch": 1, "num_minibatch": 1, **over})).algo


@pytest.mark.parametrize("env,algo", [(e, a) for e in SAR_ENVS for a in ("pem_happo", "pem_mappo")])
def test_actor_set_log_prob_and_entropy_equal_unpadded_reference(env, algo):
    tr = _trainer(env, algo)
    actors, policy = tr.actors, tr.actors.policy
    assert tr.env.heterogeneous and actors.shared == (algo == "pem_mappo")
    b, rng = 40, np.random.default_rng(0)
    params = actors.init(jax.random.PRNGKey(3))
    # non-trivial heads and stds, so that a wrong column or dim would show
    params = jax.tree_util.tree_map(lambda v: v + 0.3 * rng.normal(size=v.shape).astype(np.float32), params)
    obs = _batch(tr, jax.random.PRNGKey(4), b)
    amask = jnp.asarray(actors.action_mask)

    @jax.jit
    def run(params, obs, key):
        a, logp = actors.act(key, params, obs)
        out, std = actors.apply_all(params, actors.actor_input(obs))
        return a, logp, policy.entropy(out, std, amask), out

    a, logp, ent, out = run(params, obs, jax.random.PRNGKey(5))
    a, logp, ent = np.asarray(a), np.asarray(logp), np.asarray(ent)
    for agent in range(tr.env.num_agents):
        x, p, in_idx, act_idx = _agent_slice(tr, agent, np.asarray(obs), params)
        ref_out, ref_std = _np_actor(p, x, in_idx, act_idx, tr.cfg)
        if tr.env.continuous:
            a_i = a[:, agent, act_idx].astype(np.float64)
            assert np.all(a[:, agent, len(act_idx):] == 0.0)        # nothing sampled into padding
        else:
            a_i = a[:, agent]
            assert a_i.min() >= 0 and a_i.max() < len(act_idx)      # only valid actions sampled
        ref_lp, ref_ent = _np_logp_entropy(ref_out, ref_std, a_i)
        np.testing.assert_allclose(np.asarray(out)[:, agent, act_idx], ref_out, rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(logp[:, agent], ref_lp, rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(ent[:, agent], ref_ent, rtol=1e-4, atol=1e-5)

    # garbage in padded observation entries, padded action dims and (per-agent actors) the head
    # columns / log-stds of invalid action dims: the same actions, log-probs and entropies
    g_obs = _garbage(rng, obs, actors.obs_mask)
    g_params = params
    if not actors.shared:
        head = params["params"]["Dense_0"]
        g_params = {"params": {**params["params"],
                               "Dense_0": {"kernel": _garbage(rng, head["kernel"], amask[:, None, :]),
                                           "bias": _garbage(rng, head["bias"], amask)}}}
        if tr.env.continuous:
            g_params["params"]["log_std"] = _garbage(rng, params["params"]["log_std"], amask)
    a2, logp2, ent2, _ = run(g_params, g_obs, jax.random.PRNGKey(5))
    np.testing.assert_array_equal(np.asarray(a2), a)
    np.testing.assert_array_equal(np.asarray(logp2), logp)
    np.testing.assert_array_equal(np.asarray(ent2), ent)
    if tr.env.continuous:  # garbage in the padded action dims of the actions being scored
        @jax.jit
        def score(a):
            out, std = actors.apply_all(params, actors.actor_input(obs))
            return policy.log_prob(a, out, std, amask)
        g_a = _garbage(rng, jnp.asarray(a), amask)
        np.testing.assert_array_equal(np.asarray(score(g_a)), np.asarray(score(jnp.asarray(a))))


def _spy_update(tr, seen):
    """The trainer's ActorUpdate with an objective that records the factor M it is given."""
    def objective(logp, old_logp, adv, factor, clip):
        jax.debug.callback(lambda f: seen.append(np.asarray(f)), jnp.broadcast_to(factor, adv.shape),
                           ordered=True)
        return happo_actor_objective(logp, old_logp, adv, factor, clip)
    return dataclasses.replace(tr.actor_update, objective=objective)


def _update_inputs(tr, key, b=48):
    actors, policy = tr.actors, tr.actors.policy
    k_p, k_o, k_a, k_adv = jax.random.split(key, 4)
    params = actors.init(k_p)
    opt = tr.actor_tx.init(params) if actors.shared else jax.vmap(tr.actor_tx.init)(params)
    obs = _batch(tr, k_o, b)
    out, std = actors.apply_all(params, actors.actor_input(obs))
    # actions from a wider policy, so that the updated ratios (hence M) are far from 1
    actions = policy.sample(k_a, out, std * 3.0, jnp.asarray(actors.action_mask))
    old_logp = policy.log_prob(actions, out, std, jnp.asarray(actors.action_mask)) + 0.1
    adv = jax.random.normal(k_adv, (b,))
    return params, opt, obs, actions, old_logp, adv


@pytest.mark.parametrize("env", SAR_ENVS)
def test_happo_factor_and_pem_use_only_valid_dims(env):
    """HAPPO's sequential update (PEM scalar mode): the factor M each agent receives, the PEM
    state and term after two updates equal the unpadded numpy reference, and garbage in the
    padding changes none of them nor any updated parameter."""
    tr = _trainer(env, "pem_happo", actor_lr=3e-2)
    cfg, n = tr.cfg, tr.env.num_agents
    seen = []
    upd = _spy_update(tr, seen)
    params0, opt, obs, actions, old_logp, adv = _update_inputs(tr, jax.random.PRNGKey(11))
    step = jax.jit(upd.sequential)
    keys = jax.random.split(jax.random.PRNGKey(12), 2)

    def two_updates(obs, actions):
        seen.clear()
        p1, o1, s1, _ = step(keys[0], params0, opt, upd.init_pem(params0), obs, actions, old_logp, adv)
        p2, _, s2, met = step(keys[1], p1, o1, s1, obs, actions, old_logp, adv)
        return p1, p2, s2, met, [f.copy() for f in seen]

    p1, p2, s2, met, factors = two_updates(obs, actions)
    assert len(factors) == 2 * n

    def ref(params, agent):
        x, p, in_idx, act_idx = _agent_slice(tr, agent, np.asarray(obs), params)
        out, std = _np_actor(p, x, in_idx, act_idx, cfg)
        a = np.asarray(actions)[:, agent]
        return _np_logp_entropy(out, std, a[:, act_idx].astype(np.float64) if tr.env.continuous else a)

    # M of the k-th agent in the second update's order = product of the earlier agents' new/old ratios
    order = np.asarray(jax.random.permutation(jax.random.split(keys[1])[0], n))
    m = np.ones(len(adv))
    for k, agent in enumerate(order):
        np.testing.assert_allclose(factors[n + k], m, rtol=2e-4)
        m = m * np.exp(ref(p2, agent)[0] - np.asarray(old_logp)[:, agent])
    assert np.ptp(factors[-1]) > 1e-3  # the last agent's M really varies over samples
    # PEM (paper roles, t = 1 is odd): h_prev = H(params1), m_odd = (1 - beta) dH, m_even = 0,
    # term = (1 + beta) m_odd, logged as the mean over agents
    beta = cfg.pem.beta
    h0 = np.array([ref(params0, i)[1].mean() for i in range(n)])
    h1 = np.array([ref(p1, i)[1].mean() for i in range(n)])
    np.testing.assert_array_equal(np.asarray(s2.t), [2] * n)
    np.testing.assert_allclose(np.asarray(s2.h_prev), h1, rtol=1e-4)
    np.testing.assert_allclose(np.asarray(s2.m_odd), (1 - beta) * (h1 - h0), rtol=2e-3, atol=1e-6)
    np.testing.assert_allclose(float(met["pem_term"]), np.mean((1 + beta) * (1 - beta) * (h1 - h0)),
                               rtol=2e-3, atol=1e-6)
    assert np.all(np.abs(h1 - h0) > 1e-4)  # the updates moved the entropies: the check is not 0 == 0

    # garbage in padded obs and action entries: bitwise the same M, PEM state, metrics, parameters
    rng = np.random.default_rng(1)
    g_obs = _garbage(rng, obs, tr.actors.obs_mask)
    g_act = _garbage(rng, actions, tr.actors.action_mask) if tr.env.continuous else actions
    gp1, gp2, gs2, gmet, gfactors = two_updates(g_obs, g_act)
    for a, b in zip(factors, gfactors):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(jax.tree_util.tree_leaves((p1, p2, s2, met)), jax.tree_util.tree_leaves((gp1, gp2, gs2, gmet))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.parametrize("env", SAR_ENVS)
def test_mappo_shared_path_uses_only_valid_dims(env):
    """MAPPO (shared actor, agent id appended): per-agent entropies logged by the update equal the
    unpadded reference, and garbage in the padding changes no parameter, PEM state or metric."""
    tr = _trainer(env, "pem_mappo")
    n = tr.env.num_agents
    params0, opt, obs, actions, old_logp, adv = _update_inputs(tr, jax.random.PRNGKey(21))
    step = jax.jit(tr.actor_update.simultaneous)
    state0 = tr.actor_update.init_pem(params0)
    p1, _, s1, met = step(jax.random.PRNGKey(22), params0, opt, state0, obs, actions, old_logp, adv)
    h0 = []
    for agent in range(n):
        x, p, in_idx, act_idx = _agent_slice(tr, agent, np.asarray(obs), params0)
        out, std = _np_actor(p, x, in_idx, act_idx, tr.cfg)
        a = np.asarray(actions)[:, agent]
        h0.append(_np_logp_entropy(out, std, a[:, act_idx].astype(np.float64) if tr.env.continuous else a)[1].mean())
    # one gradient step: the logged entropy is the pre-step one; the PEM warm start stores it
    np.testing.assert_allclose(np.asarray(met["entropy_per_agent"]), h0, rtol=1e-4)
    np.testing.assert_allclose(np.asarray(s1.h_prev), h0, rtol=1e-4)
    np.testing.assert_allclose(float(met["pem_term"]), tr.cfg.onpolicy.entropy_coef * np.mean(h0), rtol=1e-4)

    rng = np.random.default_rng(2)
    g_obs = _garbage(rng, obs, tr.actors.obs_mask)
    g_act = _garbage(rng, actions, tr.actors.action_mask) if tr.env.continuous else actions
    gp1, _, gs1, gmet = step(jax.random.PRNGKey(22), params0, opt, state0, g_obs, g_act, old_logp, adv)
    for a, b in zip(jax.tree_util.tree_leaves((p1, s1, met)), jax.tree_util.tree_leaves((gp1, gs1, gmet))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_padding_with_huge_or_nonfinite_garbage():
    """The env pads with zeros, so this never happens in training; the contract is stricter."""
    tr = _trainer("sar", "happo")
    params = tr.actors.init(jax.random.PRNGKey(0))
    obs = _batch(tr, jax.random.PRNGKey(1), 8)
    act = jax.jit(lambda o: tr.actors.act(jax.random.PRNGKey(2), params, o)[1])
    clean = np.asarray(act(obs))
    failures = []
    for junk in (1e20, np.inf, np.nan):
        got = np.asarray(act(jnp.where(jnp.asarray(tr.actors.obs_mask), obs, jnp.float32(junk))))
        if not np.array_equal(got, clean):
            failures.append(junk)
    assert not failures, f"padding values {failures} changed the log-probs"


# ---- experiments/sar_fig3.py -------------------------------------------------------------------
def _study():
    import importlib.util
    from pathlib import Path
    path = Path(__file__).resolve().parents[1] / "experiments" / "sar_fig3.py"
    spec = importlib.util.spec_from_file_location("sar_fig3", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("argv,needle", [
    (["--envs", "sar,moon"], "unknown 'moon'"),
    (["--algos", "ppo"], "unknown 'ppo'"),
    (["--algos", "qmix", "--envs", "sar"], "no (env, algo) pair fits"),
    (["--variants", "maybe"], "unknown 'maybe'"),
    (["--steps", "0"], ">= 1"),
    (["--steps", "lots"], "not a number"),
    (["--seeds", "0"], "positive"),
    (["--baseline-episodes", "1"], ">= 2"),
    (["--frobnicate"], "unrecognized arguments"),
])
def test_study_bad_arguments_are_one_line_errors(argv, needle, capsys):
    with pytest.raises(SystemExit) as exc:
        _study().parse_args(argv)
    assert exc.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("sar_fig3: error:") and needle in lines[0], lines


def test_study_cells_follow_the_action_spaces_and_variants():
    st = _study()
    a = st.parse_args([])
    assert set(a.configs) == {(e, al, v) for e in ("sar", "sar_discrete") for al in st.DEFAULT_ALGOS[st.action_space(e)]
                              for v in ("default", "no-shaping", "fixed-order")}
    a = st.parse_args(["--algos", "masac,ddqn,pem_mappo", "--variants", "plain"])
    assert set(a.configs) == {("sar", "masac", "plain"), ("sar", "pem_mappo", "plain"),
                              ("sar_discrete", "ddqn", "plain"), ("sar_discrete", "pem_mappo", "plain")}
    assert set(a.skipped) == {("sar", "ddqn"), ("sar_discrete", "masac")}
    for (env, algo, variant), cfg in a.configs.items():
        assert st.shaping_of(cfg) == "off" and cfg.env_kwargs["victim_order"] == "fixed"
        assert st.variant_of(cfg) == variant
        assert cfg.env == env and cfg.algo == algo
    # the config file turns both options on; each variant switches one off
    on = st.config_for("sar", "pem_mappo", 1000, 2)
    assert st.shaping_of(on) == "on" and on.env_kwargs["victim_order"] == "nearest"
    assert st.shaping_of(st.config_for("sar", "happo", 1000, 2, "no-shaping")) == "off"
    fixed = st.config_for("sar_discrete", "happo", 1000, 2, "fixed-order")
    assert st.shaping_of(fixed) == "on" and fixed.env_kwargs["victim_order"] == "fixed"


def test_study_goal_verdicts_take_the_best_pem_variant():
    verdicts = _study().goal_verdicts
    row = lambda env, algo, m, v="default": {"env": env, "algo": algo, "final_mean": m, "final_ci95": 0.1, "variant": v}
    v = verdicts([row("sar", "pem_mappo", 0.7), row("sar", "pem_happo", 0.85, "no-shaping"), row("sar", "mappo", 0.95),
                  row("sar_discrete", "pem_happo", 0.5)], ["sar", "sar_discrete"])
    assert v["sar"].startswith("met (best: PEM+HAPPO (no-shaping) 0.850")
    assert v["sar_discrete"].startswith("missed by 0.100")
    assert verdicts([row("sar", "mappo", 0.95)], ["sar"]) == {}


def test_study_pem_comparisons_use_the_default_variant():
    st = _study()
    row = lambda algo, finals, v="default": {"env": "sar", "algo": algo, "variant": v, "final_per_seed": finals}
    comps = st.pem_comparisons([row("pem_happo", [0.9, 0.8, 0.95, 0.85]), row("happo", [0.5, 0.6, 0.4, 0.7]),
                                row("happo", [1.0, 1.0, 1.0, 1.0], "no-shaping")])
    (c,) = comps
    assert (c["pem"], c["base"], c["env"], c["seeds"]) == ("pem_happo", "happo", "sar", 4)
    assert c["p"] == 1.0 and c["final_diff"] == pytest.approx(0.875 - 0.55)
    assert st.comparison_lines(comps)[0].startswith("P(PEM+HAPPO > HAPPO) on sar: 1.00")


@pytest.mark.slow
def test_study_tiny_run(tmp_path, monkeypatch, capsys):
    """One minuscule cell: baselines, table, JSON and both PNGs written; numbers consistent;
    --resume keeps the cell."""
    st = _study()
    real = st.config_for
    monkeypatch.setattr(st, "config_for", lambda *a: real(*a).replace(
        num_envs=2, rollout_len=8, hidden=(8,), eval_episodes=2, eval_every=1))
    argv = ["--steps", "32", "--seeds", "2", "--envs", "sar", "--algos", "pem_happo", "--variants", "default",
            "--baseline-episodes", "4", "--out", str(tmp_path / "res"), "--runs", str(tmp_path / "runs"),
            "--no-progress"]
    assert st.main(argv) == 0
    res = json.loads((tmp_path / "res" / "sar_fig3.json").read_text())
    (row,) = res["runs"]
    assert row["final_mean"] == pytest.approx(np.mean(row["final_per_seed"])) and row["variant"] == "default"
    assert res["complete"] and res["goals"]["verdicts"]["sar"] == st.goal_verdicts([row], ["sar"])["sar"]
    assert len(row["curve_env_steps"]) == 2 and np.asarray(row["curve_eval_normalized_return"]).shape == (2, 2)
    for k in st.DIAGNOSTICS:
        assert np.asarray(row[f"curve_{k}"]).shape == (2, 2), k
    out = capsys.readouterr().out
    assert f"| sar | PEM+HAPPO | default | 32 | 2 | {row['final_mean']:.3f} ± {row['final_ci95']:.3f} |" in out
    for name in ("sar_fig3.png", "sar_fig3_diagnostics.png"):
        assert (tmp_path / "res" / name).stat().st_size > 0
    assert st.main(argv + ["--resume"]) == 0
    assert "kept from" in capsys.readouterr().out
    # a resumed run over another env keeps the first env's row and baselines in the JSON and figures
    assert st.main([*argv[:5], "sar_discrete", *argv[6:], "--resume"]) == 0
    res = json.loads((tmp_path / "res" / "sar_fig3.json").read_text())
    assert {r["env"] for r in res["runs"]} == {"sar", "sar_discrete"} and set(res["baselines"]) == {"sar", "sar_discrete"}


def test_shaping_discount_must_match_the_trainers():
    from pemjax.config import ConfigError, load_config
    with pytest.raises(ConfigError, match=r"set env_kwargs.shape_gamma=0.95"):
        load_config("sar", "happo", {"gamma": 0.95, "env_kwargs": {"shape_approach": 0.5, "shape_gamma": 0.99}})
    cfg = load_config("sar", "happo", {"gamma": 0.95, "env_kwargs": {"shape_approach": 0.5, "shape_gamma": 0.95}})
    assert cfg.env_kwargs["shape_gamma"] == 0.95
    # without shaping the env's shape_gamma is unused and not checked
    load_config("sar", "happo", {"gamma": 0.95, "env_kwargs": {"shape_approach": 0.0, "shape_progress": 0.0,
                                                                 "shape_coverage": 0.0}})
