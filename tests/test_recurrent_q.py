"""Recurrent DDQN / QMIX (``--algo ddqn|qmix --set recurrent=true``): the RNN agent stepped one step
at a time against its sequence pass, TD(lambda) targets against pymarl2's backward loop, the stored
episodes against what the environment did (lengths, padding, terminal flags, the next
observations), the update's loss against a per-episode Python loop, legal actions on a map with
masks, determinism, the keys' errors, the exported policy and a bitwise resume; and (slow) a task
only a memory solves."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import (assert_the_last_sweep_point_equals_a_separate_run, nan_learner_entry_before,
                      train_and_resume_from_the_last_but_one_checkpoint)
from envs.memory import MemoryCue
from envs.wrappers import AutoResetWrapper, EpisodeStatsWrapper
from pemjax.algorithms.agent_nets import AgentRNN
from pemjax.algorithms.offpolicy import OffPolicy
from pemjax.algorithms.qlearning import td_lambda_targets
from pemjax.config import ConfigError, load_config
from pemjax.core.networks import RecurrentQ

TINY = {"num_envs": 4, "eval_every": 2, "eval_episodes": 4, "hidden": [8], "recurrent": True, "warmup_steps": 0,
        "buffer_episodes": 12, "batch_episodes": 4, "epsilon_anneal_steps": 100, "checkpoint_every": 0}


class EarlyEnd(MemoryCue):
    """``memory_cue`` (3 cues, 5 steps) whose episode terminates after ``2 + cue`` steps (2 to 4, so
    always before the time limit), every agent rewarded the step's number (1, 2, ...)."""

    def __init__(self):
        super().__init__(num_agents=2, cues=3, length=5)

    def step(self, key, state, actions):
        obs, new, _, _, trunc, info = super().step(key, state, actions)
        done = jnp.full((self.num_agents,), new.step >= 2 + state.cue)
        return obs, new, jnp.full((self.num_agents,), new.step.astype(jnp.float32)), done, trunc, info


def _early_family(algo="qmix", **over):
    cfg = load_config("memory_cue", algo, {**TINY, "env_kwargs": {"cues": 3, "length": 5}, "total_steps": 200,
                                           **over})
    return cfg, OffPolicy(cfg, EpisodeStatsWrapper(AutoResetWrapper(EarlyEnd())))


@pytest.fixture(scope="module")
def early():
    """Three recurrent QMIX iterations on ``EarlyEnd`` (12 episodes in the buffer)."""
    cfg, fam = _early_family()
    step = jax.jit(fam.iteration)
    st = fam.init(jax.random.PRNGKey(3))
    mets = []
    for _ in range(3):
        st, m = step(st)
        mets.append(jax.device_get(m))
    return cfg, fam, st, mets


# ---- the RNN agent --------------------------------------------------------------------------------
@pytest.mark.parametrize("shared", [True, False])
def test_rnn_agent_steps_equal_its_sequence_pass_and_ignore_padding(shared):
    """Heterogeneous agents (observation sizes 3 and 5 of 5): stepping the agents one step at a
    time with their states equals the sequence pass, a state zeroed by ``start`` equals a fresh
    sequence from there, and garbage in an agent's padded entries changes nothing."""
    mask = np.array([[1, 1, 1, 0, 0], [1, 1, 1, 1, 1]], bool)
    net = AgentRNN(RecurrentQ((6,), 4, layers=2), 2, mask, shared=shared)
    params = net.init(jax.random.PRNGKey(0))
    obs = jax.random.normal(jax.random.PRNGKey(1), (3, 7, 2, 5)) * mask
    start = jnp.zeros((3, 7), bool).at[1, 4].set(True)
    seq, step = jax.jit(net.apply_seq), jax.jit(net.step)
    q, h_t = seq(params, obs, net.initial_state(3), start)
    assert q.shape == (3, 7, 2, 4) and h_t.shape == (3, 2, 2, 6)
    h, steps = net.initial_state(3), []
    for t in range(7):
        qt, h = step(params, obs[:, t], h, start[:, t])
        steps.append(qt)
    np.testing.assert_allclose(np.stack(steps, 1), q, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(h, h_t, rtol=1e-5, atol=1e-6)
    fresh, _ = jax.jit(net.apply_seq)(params, obs[1:2, 4:], net.initial_state(1), jnp.zeros((1, 3), bool))
    np.testing.assert_allclose(q[1:2, 4:], fresh, rtol=1e-5, atol=1e-6)
    garbage = jnp.where(mask, obs, 1e3 * jax.random.normal(jax.random.PRNGKey(2), obs.shape))
    np.testing.assert_allclose(seq(params, garbage, net.initial_state(3), start)[0], q, rtol=1e-5, atol=1e-6)


# ---- TD(lambda) -----------------------------------------------------------------------------------
def pymarl2_td_lambda(rewards, terminated, mask, target_qs, gamma, lam):
    """pymarl2's backward recursion: ``target_qs [B, T + 1]`` (column t = the value of the state at
    step t), ``ret_T = target_qs_T (1 - any terminated)``, ``ret_t = lam gamma ret_{t+1} + mask_t (r_t
    + (1 - lam) gamma target_qs_{t+1} (1 - terminated_t))``; the targets are ``ret[:, :T]``."""
    b, t = rewards.shape
    ret = np.zeros((b, t + 1))
    ret[:, -1] = target_qs[:, -1] * (1 - terminated.sum(1))
    for i in range(t - 1, -1, -1):
        ret[:, i] = lam * gamma * ret[:, i + 1] + mask[:, i] * (
            rewards[:, i] + (1 - lam) * gamma * target_qs[:, i + 1] * (1 - terminated[:, i]))
    return ret[:, :-1]


@pytest.mark.parametrize("lam", [0.0, 0.6, 1.0])
def test_td_lambda_targets_equal_pymarl2s_loop(lam):
    """Episodes of random lengths in a 9-step window: those shorter than the window terminate at
    their last step, full-length ones are cut by the time limit (bootstrap) or terminate there."""
    rng = np.random.default_rng(0)
    b, t, gamma = 64, 9, 0.9
    length = rng.integers(1, t + 1, b)
    mask = (np.arange(t)[None] < length[:, None]).astype(np.float64)
    terminated = np.zeros((b, t))
    ends = (length < t) | (rng.random(b) < 0.5)
    terminated[np.arange(b)[ends], length[ends] - 1] = 1.0
    rewards, q = rng.normal(size=(b, t)) * mask, rng.normal(size=(b, t + 1))
    want = pymarl2_td_lambda(rewards, terminated, mask, q, gamma, lam)
    got = np.asarray(td_lambda_targets(jnp.asarray(rewards, jnp.float32), jnp.asarray(1 - terminated, jnp.float32),
                                       jnp.asarray(q[:, 1:], jnp.float32), jnp.asarray(mask, jnp.float32), gamma, lam))
    np.testing.assert_allclose(got * mask, want * mask, rtol=1e-5, atol=1e-5)
    if lam == 0.0:   # the one-step targets
        np.testing.assert_allclose(got * mask, (rewards + gamma * (1 - terminated) * q[:, 1:]) * mask, rtol=1e-5, atol=1e-5)
    if lam == 1.0:   # the discounted return to the end (+ the bootstrap of an episode cut by the limit)
        for i in range(b):
            n = length[i]
            mc = sum(gamma ** k * rewards[i, k] for k in range(n)) + (0 if ends[i] else gamma ** n * q[i, n])
            assert abs(got[i, 0] - mc) < 1e-4
    # per-agent values broadcast the episode's rewards and flags over the agent axis
    per_agent = np.asarray(td_lambda_targets(jnp.asarray(rewards, jnp.float32), jnp.asarray(1 - terminated, jnp.float32),
                                             jnp.stack([jnp.asarray(q[:, 1:], jnp.float32)] * 3, -1),
                                             jnp.asarray(mask, jnp.float32), gamma, lam))
    np.testing.assert_allclose(per_agent, np.stack([got] * 3, -1), rtol=1e-6)


# ---- what an iteration stores ---------------------------------------------------------------------
def test_stored_episodes_are_what_the_environment_did(early):
    """Each stored episode: ``filled`` is 1 for exactly its ``2 + cue`` steps, ``terminated`` 1 at its
    last step only, the team reward the step's number, observation 0 shows the cue and observations
    1 .. length are the cue-less ones the env produced (the last one before the auto-reset)."""
    cfg, fam, st, mets = early
    ep = jax.device_get(jax.tree_util.tree_map(lambda v: v[0], st.buffer.experience))   # the item buffer's rows
    assert ep["obs"].shape == (12, 6, 2, 5) and ep["action"].shape == (12, 5, 2)
    for i in range(12):
        cue = int(np.argmax(ep["obs"][i, 0, 0, :3]))
        n = 2 + cue
        assert ep["obs"][i, 0, 0, :3].sum() == 1 and ep["obs"][i, 0, 0, 3] == 1       # the cue, first-step flag
        np.testing.assert_array_equal(ep["filled"][i], np.arange(5) < n)
        np.testing.assert_array_equal(ep["terminated"][i], np.arange(5) == n - 1)
        np.testing.assert_array_equal(ep["reward"][i, :n], np.arange(1, n + 1))
        for t in range(1, n + 1):
            np.testing.assert_array_equal(ep["obs"][i, t, 0], [0, 0, 0, 0, float(t == 4)])
    lengths = ep["filled"].sum(1)
    for k, m in enumerate(mets):   # the metrics count the iteration's own episodes (4 each)
        assert m["episodes"] == 4 and m["episode_length"] == lengths[4 * k:4 * k + 4].mean()
        np.testing.assert_allclose(m["train_return"], np.mean([2 * n * (n + 1) / 2 for n in lengths[4 * k:4 * k + 4]]))
    assert fam.steps_per_iteration == 4 * 5 and [m["updating"] for m in mets] == [1.0] * 3
    # the steps really taken (epsilon's clock): the episodes' lengths, the padding not counted
    assert [int(m["steps_taken"]) for m in mets] == np.cumsum([lengths[4 * k:4 * k + 4].sum() for k in range(3)]).tolist()
    assert int(st.steps_taken) == lengths.sum() < 3 * 4 * 5
    assert mets[-1]["epsilon"] == pytest.approx(1.0 - 0.95 * lengths.sum() / 100)


def test_the_update_loss_equals_a_per_episode_loop(early):
    """QMIX with TD(0.6) on the stored episodes and a target network that differs from the online
    one: the update's loss equals stepping both networks through each episode one step at a time,
    double-Q next values, the two mixers, pymarl2's TD(lambda) loop and the mean over filled steps."""
    cfg, fam, st, _ = early
    cfg = cfg.replace(td_lambda=0.6)
    learner = OffPolicy(cfg, fam.env).learner
    ls = dict(st.learner)
    ls["target"] = jax.tree_util.tree_map(lambda p: p + 0.3 * jnp.sin(7.0 * p + 1.0), ls["params"])
    ep = jax.tree_util.tree_map(lambda v: v[0, :6], st.buffer.experience)
    _, met = jax.jit(learner.update)(jax.random.PRNGKey(0), ls, jax.tree_util.tree_map(lambda v: v[None], ep))

    ep = jax.device_get(ep)
    b, t1 = ep["obs"].shape[:2]

    step = jax.jit(learner.q_net.step)

    def q_steps(p):
        h, out = learner.q_net.initial_state(b), []
        for t in range(t1):
            q, h = step(p, ep["obs"][:, t], h, jnp.zeros((b,), bool))
            out.append(np.asarray(q, np.float64))
        return np.stack(out, 1)                                                          # [B, T+1, N, A]

    q_on, q_tg = q_steps(ls["params"]["q"]), q_steps(ls["target"]["q"])
    a_next = q_on[:, 1:].argmax(-1)
    q_next = np.take_along_axis(q_tg[:, 1:], a_next[..., None], -1)[..., 0]               # [B, T, N]
    q_i = np.take_along_axis(q_on[:, :-1], ep["action"][..., None], -1)[..., 0]
    mix = lambda p, q, s: np.asarray(learner.mixer.apply(p, jnp.asarray(q, jnp.float32), jnp.asarray(s)), np.float64)
    tot_next = mix(ls["target"]["mixer"], q_next, ep["gs"][:, 1:])
    tot = mix(ls["params"]["mixer"], q_i, ep["gs"][:, :-1])
    boot = np.concatenate([np.zeros((b, 1)), tot_next], 1)                              # column t = state t
    y = pymarl2_td_lambda(ep["reward"], ep["terminated"], ep["filled"], boot, cfg.gamma, 0.6)
    want = np.sum(ep["filled"] * (tot - y) ** 2) / ep["filled"].sum()
    np.testing.assert_allclose(float(met["q_loss"]), want, rtol=2e-4)
    np.testing.assert_allclose(float(met["q_taken"]), np.sum(ep["filled"][..., None] * q_i) / (2 * ep["filled"].sum()),
                               rtol=2e-4)

    # DDQN on the same episodes and Q networks: per-agent targets, the loss also averaged over agents
    ddqn = OffPolicy(cfg.replace(algo="ddqn"), fam.env).learner
    only_q = {k: {"q": v["q"]} if k in ("params", "target") else v for k, v in ls.items() if k != "opt"}
    only_q["opt"] = ddqn.tx.init(only_q["params"])
    _, met = jax.jit(ddqn.update)(jax.random.PRNGKey(0), only_q, jax.tree_util.tree_map(lambda v: jnp.asarray(v)[None], ep))
    y_i = np.stack([pymarl2_td_lambda(ep["reward"], ep["terminated"], ep["filled"],
                                      np.concatenate([np.zeros((b, 1)), q_next[..., i]], 1), cfg.gamma, 0.6)
                    for i in range(2)], -1)
    want = np.sum(ep["filled"][..., None] * (q_i - y_i) ** 2) / (2 * ep["filled"].sum())
    np.testing.assert_allclose(float(met["q_loss"]), want, rtol=2e-4)


# ---- the engine's promises ------------------------------------------------------------------------
@pytest.mark.integration   # two whole runs on a StarCraft-like map (the default suite keeps to 6 minutes)
def test_recurrent_q_learning_is_deterministic_and_keeps_to_legal_actions(algo="qmix"):
    """QMIX on terran_5v5 (legal-action masks, 30-step episodes): two runs of 2 seeds are bitwise equal,
    env_steps counts num_envs x max_steps per iteration, losses are finite once learning starts,
    every stored action of a filled step was legal, and the evaluation carries the states."""
    from pemjax.train import make_train

    cfg = load_config("terran_5v5", algo, {**TINY, "env_kwargs": {"max_steps": 30}, "total_steps": 360,
                                           "warmup_steps": 1, "td_lambda": 0.5})
    train = jax.jit(jax.vmap(make_train(cfg)))
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    out, again = train(keys), train(keys)
    for a, b in zip(jax.tree_util.tree_leaves(out), jax.tree_util.tree_leaves(again)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    met = jax.device_get(out["metrics"])
    np.testing.assert_array_equal(met["env_steps"][0], 120 * np.arange(1, 4))
    np.testing.assert_array_equal(met["updating"], [[0, 1, 1]] * 2)   # the warm-up: the first iteration
    assert np.all(np.isfinite(met["q_loss"])) and np.all(met["q_loss"][:, 1:] > 0)
    assert np.all(met["episode_length"] <= 30) and np.all(met["episode_length"] > 0)
    ep = jax.device_get(jax.tree_util.tree_map(lambda v: v[:, 0], out["state"].buffer.experience))
    legal = np.take_along_axis(ep["avail"][:, :, :-1], ep["action"][..., None], -1)[..., 0]   # [S, E, T, N]
    assert legal[ep["filled"] > 0].all()
    assert np.isfinite(np.asarray(out["eval"]["eval_return"])).all()


@pytest.mark.parametrize("over,needle", [
    ({"algo": "masac"}, "recurrent networks exist for the on-policy family"),
    ({"recurrent": False, "td_lambda": 0.5}, "td_lambda=0.5 is invalid; needs whole episodes"),
    ({"td_lambda": 1.5}, "td_lambda=1.5 is invalid; must lie in [0, 1]"),
    ({"batch_episodes": 20}, "batch_episodes=20 is invalid; must not exceed buffer_episodes=12"),
    ({"buffer_episodes": 3, "batch_episodes": 2}, "buffer_episodes=3 is invalid; must hold at least one iteration's num_envs=4"),
    ({"episode_updates": 0}, "episode_updates=0 is invalid; must be a positive integer"),
])
def test_recurrent_q_config_errors_are_one_line(over, needle):
    over = dict(over)
    algo = over.pop("algo", "qmix")
    env = "spread" if algo == "masac" else "memory_cue"
    with pytest.raises(ConfigError) as e:
        load_config(env, algo, {**TINY, "total_steps": 200, **over})
    assert needle in str(e.value) and "\n" not in str(e.value), str(e.value)


@pytest.mark.integration   # a run, a checkpoint resume and the exported policy: the integration suite
def test_recurrent_qmix_resumes_bitwise_and_exports_a_policy_with_its_state(tmp_path):
    from pemjax.policy import load_policy

    cfg = load_config("memory_cue", "qmix", {**TINY, "total_steps": 320, "checkpoint_every": 2, "seeds": 2,
                                             "warmup_steps": 16})
    res = train_and_resume_from_the_last_but_one_checkpoint(cfg, tmp_path, every=2)
    run = res["run_dir"]

    # the exported policy, stepped through an episode, acts as the greedy sequence pass does
    act, env = load_policy(run, seed=1)
    assert act.recurrent and act.initial_state.shape == (2, 1, 8)
    obs, state = env.reset(jax.random.PRNGKey(5))
    seen, actions, h = [], [], None
    for t in range(4):
        a, h = act(obs, state=h)
        seen.append(obs)
        actions.append(a)
        obs, state, *_ = env.step(jax.random.PRNGKey(t), state, a)
    learner = OffPolicy(cfg, EpisodeStatsWrapper(AutoResetWrapper(MemoryCue()))).learner
    params = jax.tree_util.tree_map(lambda x: x[1], res["output"]["state"].learner["params"]["q"])
    q, _ = learner.q_net.apply_seq(params, jnp.stack(seen)[None], learner.initial_state(1), jnp.zeros((1, 4), bool))
    np.testing.assert_array_equal(np.stack(actions), np.asarray(jnp.argmax(q[0], -1)))


@pytest.mark.integration   # two compiles of a whole run
def test_a_recurrent_qmix_sweep_point_equals_a_separate_run_with_that_value():
    """``td_lambda`` swept (traced, one compile for both points) against a run with the last point's
    value baked in: the same metrics; the two points train differently."""
    cfg = load_config("memory_cue", "qmix", {**TINY, "total_steps": 160, "sweep": {"td_lambda": [0.0, 0.8]}})
    assert_the_last_sweep_point_equals_a_separate_run(cfg, "q_loss")


@pytest.mark.integration   # a CLI run to its guard
def test_nan_guard_stops_a_recurrent_qmix_run_with_the_last_good_checkpoint(tmp_path, capsys):
    """Seed 1's Q networks made NaN just before iteration 5: the guard names the Q loss at iteration
    5, seed 1; the checkpoints up to iteration 4 stay and nothing final is written."""
    import json

    from pemjax.cli import main as cli_main
    from pemjax.host import checkpoint as ckpt

    wrap = nan_learner_entry_before("params", iteration=5, seed=1)
    over = {**TINY, "checkpoint_every": 2}
    rc = cli_main(["train", "--env", "memory_cue", "--algo", "qmix", "--seeds", "2", "--steps", "128", "--no-progress",
                   "--no-plot", "--out", str(tmp_path), *[f"--set={k}={json.dumps(v)}" for k, v in over.items()]],
                  wrap_step=wrap)
    err = capsys.readouterr().err.strip()
    assert rc == 3 and len(err.splitlines()) == 1 and "non-finite q_loss at iteration 5, seed 1" in err, err
    (run,) = list(tmp_path.iterdir())
    assert ckpt.valid_iterations(run / "checkpoints") == [2, 4]
    assert not (run / "summary.json").exists() and not (run / "params.msgpack").exists()


# ---- learning: a task only a memory solves -------------------------------------------------------
MEMORY_Q = {"total_steps": 40_000, "num_envs": 8, "eval_every": 10, "eval_episodes": 32, "hidden": [32],
            "warmup_steps": 0, "epsilon_anneal_steps": 10_000, "batch_episodes": 32, "buffer_episodes": 2000,
            "target_update_every": 25, "actor_lr": 1e-3, "policy_freq": 1, "train_interval": 4,
            "replay_batch_size": 128, "buffer_size": 8000}


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["qmix", "ddqn"])
def test_a_recurrent_q_network_solves_the_memory_cue_task_a_feed_forward_one_cannot(algo):
    """``memory_cue`` (2 agents, 2 cues, 4 steps): any feed-forward policy's expected team return is
    the chance level 1.0 (of 2.0). Over the last three evaluations (2 seeds x 32 episodes each) the
    recurrent run must be near 2 and the feed-forward one (same budget; 4-step train intervals,
    transitions batches of 128) near chance."""
    from pemjax.train import make_train

    finals = {}
    for recurrent in (False, True):
        cfg = load_config("memory_cue", algo, {**MEMORY_Q, "recurrent": recurrent})
        out = jax.jit(jax.vmap(make_train(cfg)))(jax.random.split(jax.random.PRNGKey(0), 2))
        finals[recurrent] = float(np.mean(np.asarray(out["eval"]["eval_return"])[:, -3:]))
    assert finals[True] >= 1.9, finals
    assert 0.6 <= finals[False] <= 1.4, finals
