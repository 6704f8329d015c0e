"""Recurrent on-policy networks (``recurrent = true``): the GRU against a numpy GRU, resets inside
a sequence, the chunked training inputs against the rollout that produced them, the keys' errors,
and a recurrent run's determinism and bitwise resume."""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import assert_the_last_sweep_point_equals_a_separate_run, train_and_resume_from_the_last_but_one_checkpoint
from pemjax.config import ConfigError, load_config

TINY = {"total_steps": 120, "num_envs": 4, "rollout_len": 10, "eval_every": 2, "eval_episodes": 2,
        "hidden": [16], "ppo_epoch": 2, "num_minibatch": 2, "critic_epoch": 1, "recurrent": True,
        "data_chunk_length": 5}


# ---- the GRU --------------------------------------------------------------------------------------
def _sigmoid(x):
    return 1.0 / (1.0 + np.exp(-x))


def numpy_gru_stack(params, x, h0, start):
    """PyTorch's GRU equations in plain numpy loops: ``x [T, B, F]``, ``h0 [B, L, H]``, ``start [T, B]``
    (zero the state first) -> the top layer's LayerNorm-ed outputs ``[T, B, H]`` and the last state."""
    layers = h0.shape[1]
    h = np.array(h0, np.float64)
    ys = np.zeros(x.shape[:2] + (h0.shape[2],))
    for t in range(x.shape[0]):
        for b in range(x.shape[1]):
            if start[t, b]:
                h[b] = 0.0
            inp = np.asarray(x[t, b], np.float64)
            for layer in range(layers):
                w_i, w_h = np.asarray(params[f"w_i{layer}"]), np.asarray(params[f"w_h{layer}"])
                b_i, b_h = np.asarray(params[f"b_i{layer}"]), np.asarray(params[f"b_h{layer}"])
                gi, gh = inp @ w_i + b_i, h[b, layer] @ w_h + b_h
                hd = h.shape[2]
                r = _sigmoid(gi[:hd] + gh[:hd])
                z = _sigmoid(gi[hd:2 * hd] + gh[hd:2 * hd])
                n = np.tanh(gi[2 * hd:] + r * gh[2 * hd:])
                h[b, layer] = (1 - z) * n + z * h[b, layer]
                inp = h[b, layer]
            mu, var = inp.mean(), inp.var()
            ln = params["LayerNorm_0"]
            ys[t, b] = (inp - mu) / np.sqrt(var + 1e-5) * np.asarray(ln["scale"]) + np.asarray(ln["bias"])
    return ys, h


@pytest.mark.parametrize("layers", [1, 2])
def test_gru_stack_equals_a_numpy_gru_with_resets(layers):
    from pemjax.core.networks import GRUStack

    t, b, f, hd = 6, 3, 5, 4
    k = jax.random.split(jax.random.PRNGKey(1), 4)
    x = jax.random.normal(k[0], (t, b, f))
    h0 = jax.random.normal(k[1], (b, layers, hd))
    start = np.zeros((t, b), bool)
    start[0, 1] = start[3, 0] = start[4, 2] = True
    net = GRUStack(hd, layers)
    params = net.init(k[2], x, h0, start)["params"]
    # non-zero biases and a LayerNorm away from its init, so every term is exercised
    params = jax.tree_util.tree_map(lambda p: p + 0.3 * jax.random.normal(k[3], p.shape), params)
    y, h_t = net.apply({"params": params}, x, h0, jnp.asarray(start))
    y_np, h_np = numpy_gru_stack(params, np.asarray(x), np.asarray(h0), start)
    np.testing.assert_allclose(np.asarray(y), y_np, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(h_t), h_np, rtol=1e-5, atol=1e-5)


def test_a_reset_inside_a_sequence_equals_two_separate_episodes():
    """A sequence whose episode restarts at step 3 gives, after the restart, exactly what a fresh
    sequence from a zero state gives, and before it what the first part alone gives."""
    from pemjax.core.networks import Actor, Policy, Seq

    policy = Policy(Actor(3, True, hidden=(8,), recurrent_layers=1), True)
    params = policy.init(jax.random.PRNGKey(0), 5)
    k1, k2 = jax.random.split(jax.random.PRNGKey(2))
    x = jax.random.normal(k1, (2, 8, 5))
    h0 = jax.random.normal(k2, (2, 1, 8))
    mask = jnp.ones((5,), bool)
    start = jnp.zeros((2, 8), bool).at[:, 3].set(True)
    out, std = policy.apply(params, Seq(x=x, h0=h0, start=start), mask)
    first, _ = policy.apply(params, Seq(x=x[:, :3], h0=h0, start=start[:, :3]), mask)
    second, _ = policy.apply(params, Seq(x=x[:, 3:], h0=jnp.zeros_like(h0), start=jnp.zeros((2, 5), bool)), mask)
    np.testing.assert_allclose(np.asarray(out[:, :3]), np.asarray(first), rtol=0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(out[:, 3:]), np.asarray(second), rtol=0, atol=1e-6)
    # and the hidden state really matters: without the reset the outputs after step 3 differ
    cont, _ = policy.apply(params, Seq(x=x, h0=h0, start=jnp.zeros_like(start)), mask)
    assert np.abs(np.asarray(cont[:, 3:]) - np.asarray(second)).max() > 1e-4
    assert std.shape == out.shape == (2, 8, 3)


@pytest.mark.parametrize("shared", [True, False])
def test_heterogeneous_agents_sequences_and_steps_use_each_agents_own_mask(shared):
    """A shared (MAPPO) and a stacked (HAPPO) recurrent actor set over agents with different
    observation masks: ``apply_all`` on a ``Seq`` equals each agent's network on its own slice
    with its own mask, garbage in the padded entries changes nothing, and stepping through the
    sequence with ``step_all`` gives the same outputs."""
    from pemjax.core.networks import Actor, Policy, Seq
    from pemjax.core.rollout import ActorSet

    n, d, a = 3, 6, 4
    obs_mask = np.ones((n, d), bool)
    obs_mask[2, 4:] = False
    policy = Policy(Actor(a, True, hidden=(8,), recurrent_layers=1), True)
    actors = ActorSet(policy, n, shared=shared, obs_mask=obs_mask, action_mask=np.ones((n, a), bool))
    params = actors.init(jax.random.PRNGKey(0))
    k1, k2 = jax.random.split(jax.random.PRNGKey(4))
    b, t = 2, 5
    x = jax.random.normal(k1, (b, t, n, d))
    h0 = jax.random.normal(k2, (b, n, 1, 8))
    start = jnp.zeros((b, t), bool).at[1, 2].set(True)
    seq = actors.actor_input(Seq(x=x, h0=h0, start=start))
    out, _ = actors.apply_all(params, seq)
    poisoned = actors.actor_input(Seq(x=x.at[:, :, 2, 4:].set(1e6), h0=h0, start=start))
    np.testing.assert_array_equal(np.asarray(actors.apply_all(params, poisoned)[0]), np.asarray(out))
    for i in range(n):
        p_i = params if shared else jax.tree_util.tree_map(lambda v: v[i], params)
        own, _ = policy.apply(p_i, ActorSet.agent_input(seq, i), jnp.asarray(actors.input_mask[i]))
        np.testing.assert_allclose(np.asarray(out[:, :, i]), np.asarray(own), rtol=1e-5, atol=1e-6)
    h, stepped = h0, []
    for step in range(t):
        o, _, h = actors.step_all(params, seq.x[:, step], h, start[:, step])
        stepped.append(o)
    np.testing.assert_allclose(np.stack(stepped, axis=1), np.asarray(out), rtol=1e-5, atol=1e-6)


# ---- the chunked training inputs against the rollout -------------------------------------------------
@pytest.mark.parametrize("algo,extra", [("happo", {}), ("mappo", {"env_kwargs": {"continuous": False, "max_steps": 7}})])
def test_chunks_from_stored_states_reproduce_the_rollouts_log_probs_and_values(algo, extra):
    """Episodes of 7 steps in rollouts of 10 cut into chunks of 5: resets fall inside chunks and
    between them, and the second rollout starts mid-episode from the carried states. Recomputed
    from each chunk's stored hidden state, every sample's log-prob and value equals the rollout's,
    for chunks of 5 and for one chunk of the whole rollout (so the chunked loss, at the rollout's
    parameters, is the whole-sequence loss)."""
    from pemjax.core.rollout import rollout_recurrent
    from pemjax.train import Engine

    over = {**TINY, "env_kwargs": {"max_steps": 7}, **extra}
    cfg = load_config("spread", algo, over)
    fam = Engine(cfg).algo
    ts = fam.init(jax.random.PRNGKey(3))
    carry = ts.rnn
    env_state, obs = ts.env_state, ts.obs
    roll = jax.jit(lambda es, o, c, k: rollout_recurrent(fam.env, fam.actors, fam.critic, ts.actor_params,
                                                         ts.critic_params, es, o, c, k, 10, cfg.reward_reduce))
    for r in range(2):   # the second rollout continues the first's episodes and hidden states
        env_state, obs, carry, traj = roll(env_state, obs, carry, jax.random.PRNGKey(10 + r))
    assert np.asarray(traj.start)[1:].any() and not np.asarray(traj.start)[0].all()   # resets mid-rollout
    @functools.partial(jax.jit, static_argnums=1)
    def recompute(traj, chunk):
        flat, obs_in, gs_in = fam.samples(traj, chunk)
        out, std = fam.actors.apply_all(ts.actor_params, fam.actors.actor_input(obs_in))
        logp = fam.actors.policy.log_prob(flat(traj.action), out, std, fam.actors.legal(None))
        return (logp, flat(traj.log_prob)), (fam.critic.values(ts.critic_params, gs_in), flat(traj.value))

    for chunk in (5, 10):
        (logp, logp_roll), (v, v_roll) = recompute(traj, chunk)
        assert logp.shape[:2] == (cfg.num_envs * 10 // chunk, chunk)
        np.testing.assert_allclose(np.asarray(logp), np.asarray(logp_roll), rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(np.asarray(v), np.asarray(v_roll), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("algo,extra", [("pem_happo", {"pem": {"mode": "gradient"}}), ("pem_mappo", {}),
                                        ("pem_hatrpo", {}),
                                        pytest.param("haa2c", {}, marks=pytest.mark.slow)])
def test_every_learner_traces_recurrent_on_a_map_with_legal_action_masks(algo, extra):
    """HAPPO's / HAA2C's sequential update, MAPPO's shared one and HATRPO's trust-region step (PEM's
    gradient and scalar modes on top) trace with recurrent networks on terran_5v5, whose legal
    actions change every step."""
    from conftest import assert_iteration_traces
    from envs import make

    env = make("terran_5v5")
    over = {**TINY, "rollout_len": 10, "num_envs": 2, "num_minibatch": 2, **extra}
    assert_iteration_traces(load_config("terran_5v5", algo, over), env.num_agents, env.obs_dim)


# ---- configs --------------------------------------------------------------------------------------
@pytest.mark.parametrize("algo,over,needle", [
    ("happo", {"data_chunk_length": 3}, "data_chunk_length=3 is invalid; must divide rollout_len=10"),
    ("happo", {"num_minibatch": 5, "num_envs": 3, "rollout_len": 10, "data_chunk_length": 10},
     "num_minibatch=5 is invalid; must divide the recurrent batch's 3 chunks"),
    ("mappo", {"critic_num_minibatch": 5}, "critic_num_minibatch=5 is invalid; must divide the recurrent batch's 8"),
    ("happo", {"data_chunk_length": 0}, "data_chunk_length=0 is invalid; must be a positive integer"),
    ("happo", {"recurrent_layers": 0}, "recurrent_layers=0 is invalid; must be a positive integer"),
    ("matd3", {}, "recurrent=True is invalid; recurrent networks exist for the on-policy family"),
])
def test_recurrent_config_errors_are_one_line(algo, over, needle):
    with pytest.raises(ConfigError) as e:
        load_config("spread", algo, {**TINY, **over})
    assert needle in str(e.value) and "\n" not in str(e.value)


def test_num_minibatch_dividing_the_steps_but_not_the_chunks_is_refused():
    # 4 envs x 10 steps = 40 samples (4 divides it) but only 4 x 10 / 10 = 4 chunks... 8 does not
    with pytest.raises(ConfigError, match="must divide the recurrent batch's 4 chunks"):
        load_config("spread", "happo", {**TINY, "data_chunk_length": 10, "num_minibatch": 8})


def test_smac_table2_recurrent_flag_gives_harls_recurrent_settings_on_top_of_the_map_files():
    from conftest import load_script

    study = load_script("experiments/smac_table2.py")
    a = study.parse_args(["--recurrent", "--steps", "3e6", "--algos", "mappo,pem_happo"])
    assert a.out.endswith("smac_table2_recurrent_3m")
    for (env, algo), cfg in a.configs.items():
        ff = load_config(env, algo, {"total_steps": 3_000_000, "seeds": 4})
        assert (cfg.recurrent, cfg.recurrent_layers, cfg.onpolicy.data_chunk_length, cfg.onpolicy.rollout_len,
                cfg.num_envs) == (True, 1, 10, 160, 20)
        # nothing else changes: the feed-forward rows' settings with the recurrent keys set
        assert cfg == ff.replace(recurrent=True, recurrent_layers=1, data_chunk_length=10, rollout_len=160)
    assert not study.parse_args(["--steps", "1e6"]).configs[("terran_5v5", "happo")].recurrent


# ---- a recurrent run: deterministic, evaluated with its state, resumed bitwise ---------------------
@pytest.mark.integration   # two runs, a checkpoint resume and the exported policy: the integration suite
def test_recurrent_run_is_deterministic_and_resumes_bitwise(tmp_path):
    cfg = load_config("spread", "pem_happo", {**TINY, "total_steps": 240, "checkpoint_every": 2, "seeds": 2})
    res = train_and_resume_from_the_last_but_one_checkpoint(cfg, tmp_path, every=2)
    run = res["run_dir"]
    ev = np.asarray(res["output"]["eval"]["eval_return"])
    assert np.isfinite(ev).all() and ev.shape[0] == 2 and not np.array_equal(ev[0], ev[1])

    # the exported policy carries the hidden state: stepping it through an episode gives the
    # actions the network gives the whole observation sequence from a zero state
    from pemjax.core.networks import Seq
    from pemjax.policy import load_policy
    from pemjax.train import Engine

    act, env = load_policy(run, seed=1)
    assert act.recurrent
    obs, state = env.reset(jax.random.PRNGKey(5))
    seen, actions, h = [], [], None
    for t in range(6):
        a, h = act(obs, state=h)
        seen.append(obs)
        actions.append(a)
        obs, state, *_ = env.step(jax.random.PRNGKey(t), state, a)
    fam = Engine(cfg).algo
    params = jax.tree_util.tree_map(lambda x: x[1], res["output"]["state"].actor_params)
    x = jnp.stack(seen)[None]                                                         # [1, 6, N, D]
    seq = Seq(x=x, h0=fam.actors.initial_state(1), start=jnp.zeros((1, 6), bool).at[0, 0].set(True))
    out, _ = fam.actors.apply_all(params, fam.actors.actor_input(seq))
    np.testing.assert_allclose(np.stack(actions), np.asarray(fam.actors.policy.mode(out, fam.actors.legal(None)))[0],
                               rtol=1e-5, atol=1e-5)


@pytest.mark.integration   # two compiles of a whole run
def test_a_recurrent_sweep_point_equals_a_separate_run_with_that_value():
    """PEM+HAPPO with recurrent networks, ``pem.beta`` swept (traced, one compile for both points),
    against a run with the last point's value baked in: the same metrics; the points differ."""
    cfg = load_config("spread", "pem_happo", {**TINY, "total_steps": 80, "sweep": {"pem.beta": [0.0, 0.9]}})
    assert_the_last_sweep_point_equals_a_separate_run(cfg, "actor_objective")


# ---- learning: a task only a memory solves -------------------------------------------------------
MEMORY = {"total_steps": 20_000, "num_envs": 16, "rollout_len": 16, "eval_every": 10, "eval_episodes": 32,
          "hidden": [32], "ppo_epoch": 4, "num_minibatch": 2, "critic_epoch": 4, "data_chunk_length": 4,
          "actor_lr": 3e-3, "critic_lr": 3e-3}


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["mappo", "happo"])
def test_a_gru_solves_the_memory_cue_task_an_mlp_cannot(algo):
    """``memory_cue`` (2 agents, 2 cues, 4 steps): the cue shows only at the first step and decides
    the last step's reward, so any feed-forward policy's expected team return is the chance level
    1.0 (of 2.0). Over the last three evaluations (2 seeds x 32 episodes each) the recurrent run
    must be near 2 and the feed-forward one near chance (its binomial std there is about 0.07)."""
    from pemjax.train import make_train

    finals = {}
    for recurrent in (False, True):
        cfg = load_config("memory_cue", algo, {**MEMORY, "recurrent": recurrent})
        out = jax.jit(jax.vmap(make_train(cfg)))(jax.random.split(jax.random.PRNGKey(0), 2))
        finals[recurrent] = float(np.mean(np.asarray(out["eval"]["eval_return"])[:, -3:]))
    assert finals[True] >= 1.9, finals
    assert 0.6 <= finals[False] <= 1.4, finals
