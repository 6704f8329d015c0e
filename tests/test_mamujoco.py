"""Multi-agent MuJoCo on brax (envs/mamujoco) against the published partitions and raw brax.

References, all independent of the wrapper's index code:
- the MuJoCo model read straight from brax's MJCF asset with ``mujoco`` (actuator -> joint names,
  joint -> qpos/qvel addresses);
- the MA-MuJoCo partitions and joint graphs (de Witt et al. 2020 / Gymnasium-Robotics MaMuJoCo),
  with every expected neighbour set and observation size worked out by hand below;
- brax itself: a rollout of the raw brax environment on the joint action scattered by a numpy
  loop over the actuator names.

Static checks run for every task; jitted ones (one compile per task) for hopper_3x1 (slide-joint
torso, termination) and ant_4x2 (free-joint torso, actuators not in leg order).
"""
from __future__ import annotations

import functools
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("brax")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
from etils import epath  # noqa: E402

import envs  # noqa: E402
from envs.mamujoco import TASKS, MaMuJoCo  # noqa: E402

ALL_TASKS = ("halfcheetah_6x1", "halfcheetah_2x3", "ant_4x2", "walker2d_2x3", "hopper_3x1", "humanoid_9|8")
ASSET = {"halfcheetah": "half_cheetah.xml", "ant": "ant.xml", "walker2d": "walker2d.xml",
         "hopper": "hopper.xml", "humanoid": "humanoid.xml"}


@functools.lru_cache(maxsize=None)
def _env(task: str, **kw) -> MaMuJoCo:
    return envs.make(task, **kw)


@functools.lru_cache(maxsize=None)
def _model(brax_name: str):
    """The MuJoCo model of brax's asset, loaded without brax's code."""
    return mujoco.MjModel.from_xml_path(str(epath.resource_path("brax") / "envs/assets" / ASSET[brax_name]))


def _names(m, obj, n):
    return [mujoco.mj_id2name(m, obj, i) for i in range(n)]


def _actuated_joints(m):
    joints = _names(m, mujoco.mjtObj.mjOBJ_JOINT, m.njnt)
    return [joints[int(j)] for j in m.actuator_trnid[:, 0]]


def _qpos(m, joint):
    return int(m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, joint)])


def _qvel(m, joint):
    return int(m.jnt_dofadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, joint)])


# ---- static: partitions, graph, sizes (every task) ------------------------------------------------
# The published partitions, as (agent -> joints) sets: de Witt et al. 2020, Gymnasium-Robotics obsk.py
PUBLISHED = {
    "halfcheetah_6x1": [{"bthigh"}, {"bshin"}, {"bfoot"}, {"fthigh"}, {"fshin"}, {"ffoot"}],
    "halfcheetah_2x3": [{"bthigh", "bshin", "bfoot"}, {"fthigh", "fshin", "ffoot"}],
    "ant_4x2": [{"hip_1", "ankle_1"}, {"hip_2", "ankle_2"}, {"hip_3", "ankle_3"}, {"hip_4", "ankle_4"}],
    "walker2d_2x3": [{"thigh_joint", "leg_joint", "foot_joint"},
                     {"thigh_left_joint", "leg_left_joint", "foot_left_joint"}],
    "hopper_3x1": [{"thigh_joint"}, {"leg_joint"}, {"foot_joint"}],
    "humanoid_9|8": [{"abdomen_x", "abdomen_y", "abdomen_z", "right_shoulder1", "right_shoulder2", "right_elbow",
                      "left_shoulder1", "left_shoulder2", "left_elbow"},
                     {"right_hip_x", "right_hip_y", "right_hip_z", "right_knee",
                      "left_hip_x", "left_hip_y", "left_hip_z", "left_knee"}],
}

# obs size = 2 per own joint + 2 per joint at graph distance 1 + torso (qpos without the horizontal
# position, all root qvel): planar robots 2 + 3 = 5, free-joint robots 5 + 6 = 11. Worked by hand:
EXPECTED_OBS_DIMS = {
    # bthigh: own + {bshin, fthigh}; bshin: own + {bthigh, bfoot}; bfoot: own + {bshin}; front alike
    "halfcheetah_6x1": (2 + 4 + 5, 2 + 4 + 5, 2 + 2 + 5, 2 + 4 + 5, 2 + 4 + 5, 2 + 2 + 5),
    # back leg + fthigh; front leg + bthigh
    "halfcheetah_2x3": (6 + 2 + 5, 6 + 2 + 5),
    # own hip and ankle + the three other hips (the hips' hyperedge)
    "ant_4x2": (4 + 6 + 11,) * 4,
    # one leg + the other thigh
    "walker2d_2x3": (6 + 2 + 5, 6 + 2 + 5),
    # thigh: + leg; leg: + thigh, foot; foot: + leg
    "hopper_3x1": (2 + 2 + 5, 2 + 4 + 5, 2 + 2 + 5),
    # upper: 9 joints + the 6 hip joints (abdomen-hip hyperedges); lower: 8 joints + the 3 abdomen joints
    "humanoid_9|8": (18 + 12 + 11, 16 + 6 + 11),
}


def test_registered_and_published_partitions():
    assert set(ALL_TASKS) <= set(envs.registered())
    for task in ALL_TASKS:
        assert [set(p) for p in TASKS[task].partition] == PUBLISHED[task], task


@pytest.mark.parametrize("task", ALL_TASKS)
def test_partition_covers_every_actuator_once_and_scatter_matches_names(task):
    env = _env(task)
    m = _model(TASKS[task].brax_env)
    actuated = _actuated_joints(m)
    listed = [j for part in TASKS[task].partition for j in part]
    assert sorted(listed) == sorted(actuated) and len(set(listed)) == len(listed) == m.nu
    assert env.action_dims == tuple(len(p) for p in PUBLISHED[task]) and env.num_agents == len(PUBLISHED[task])
    assert env.continuous and (env.action_low, env.action_high) == (-1.0, 1.0)
    # joint_action against a loop over the actuator names: actuator a reads its joint's owner slot
    actions = np.random.default_rng(0).uniform(-1, 1, (env.num_agents, env.action_dim)).astype(np.float32)
    expected = np.zeros(m.nu, np.float32)
    for a, joint in enumerate(actuated):
        agent = next(i for i, part in enumerate(TASKS[task].partition) if joint in part)
        expected[a] = actions[agent, TASKS[task].partition[agent].index(joint)]
    np.testing.assert_array_equal(np.asarray(env.joint_action(jnp.asarray(actions))), expected)


@pytest.mark.parametrize("task", ALL_TASKS)
def test_observation_sizes_differ_as_worked_out(task):
    env = _env(task)
    assert env.obs_dims == EXPECTED_OBS_DIMS[task]
    # brax's observation sizes (its docs: q without the horizontal position, qd; humanoid adds
    # com inertia 11x10, com velocity 11x6, actuator forces 23)
    assert env.global_state_dim == {"halfcheetah": 17, "ant": 27, "walker2d": 17, "hopper": 11,
                                    "humanoid": 22 + 23 + 110 + 66 + 23}[TASKS[task].brax_env]
    assert env.obs_index.shape == (env.num_agents, max(EXPECTED_OBS_DIMS[task]))


def test_sizes_differ_per_agent_and_follow_k():
    assert _env("hopper_3x1").heterogeneous and _env("humanoid_9|8").heterogeneous
    # k = 0: own joints + torso only; k = 2 on the hopper chain: every joint
    assert _env("hopper_3x1", k=0).obs_dims == (2 + 5,) * 3
    assert _env("hopper_3x1", k=2).obs_dims == (6 + 5,) * 3
    # MaMuJoCo's default categories: neighbours give qpos only
    assert _env("halfcheetah_6x1", neighbour_velocities=False).obs_dims == (9, 9, 8, 9, 9, 8)


def test_bad_arguments_raise_one_line_errors():
    for kw, word in ((dict(k=-1), "k"), (dict(max_steps=0), "max_steps"), (dict(backend="gpu"), "backend")):
        with pytest.raises(ValueError, match=word) as e:
            envs.make("hopper_3x1", **kw)
        assert "\n" not in str(e.value)
    with pytest.raises(ValueError, match="unknown task"):
        MaMuJoCo("hopper_9x9")


def test_without_brax_the_registry_imports_and_make_names_the_extra():
    code = ("import sys; sys.modules['brax'] = None\n"
            "import envs\nassert 'halfcheetah_6x1' in envs.registered()\n"
            "try:\n    envs.make('halfcheetah_6x1')\nexcept ImportError as e:\n    print('ERR', e)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    lines = [ln for ln in out.stdout.splitlines() if ln.startswith("ERR")]
    assert len(lines) == 1 and "pip install -e '.[brax]'" in lines[0]


# ---- jitted: wrapper vs raw brax --------------------------------------------------------------
T = 24  # rollout length


def _expected_obs_layout(task, m):
    """Per agent, hand-written (array, index) reads of the documented layout."""
    q, v = "q", "v"
    if task == "hopper_3x1":
        torso = [(q, _qpos(m, "rootz")), (q, _qpos(m, "rooty"))] + [(v, _qvel(m, j)) for j in ("rootx", "rootz", "rooty")]
        own_then = [["thigh_joint", "leg_joint"], ["leg_joint", "foot_joint", "thigh_joint"], ["foot_joint", "leg_joint"]]
        return [[r for j in js for r in ((q, _qpos(m, j)), (v, _qvel(m, j)))] + torso for js in own_then]
    assert task == "ant_4x2"
    root_q, root_v = _qpos(m, "root"), _qvel(m, "root")
    torso = [(q, root_q + i) for i in range(2, 7)] + [(v, root_v + i) for i in range(6)]
    layouts = []
    for leg in range(1, 5):
        joints = [f"hip_{leg}", f"ankle_{leg}"] + sorted(f"hip_{o}" for o in range(1, 5) if o != leg)
        layouts.append([r for j in joints for r in ((q, _qpos(m, j)), (v, _qvel(m, j)))] + torso)
    return layouts


@functools.lru_cache(maxsize=None)
def _rollout_fn(task):
    """jit: from (q0, qd0, step0), T steps of the wrapper (default max_steps = 1000) on agent
    actions and of raw brax on the given joint actions, from the same brax state."""
    env = _env(task)
    benv = env.brax_env
    from envs.mamujoco import MaMuJoCoState

    def run(key, q0, qd0, step0, agent_actions, joint_actions):
        bs = benv.reset(key)
        bs = bs.replace(pipeline_state=benv.pipeline_init(q0, qd0))
        ws = MaMuJoCoState(brax=bs, step=step0)

        def body(carry, xs):
            ws, bs = carry
            a, ja = xs
            obs, ws, r, term, trunc, _ = env.step(key, ws, a)
            bs = benv.step(bs, ja)
            ps, wps = bs.pipeline_state, ws.brax.pipeline_state
            out = dict(obs=obs, gs=env.global_state(ws), r=r, term=term, trunc=trunc, w_q=wps.q, w_qd=wps.qd,
                       b_obs=bs.obs, b_r=bs.reward, b_done=bs.done, b_q=ps.q, b_qd=ps.qd)
            return (ws, bs), out

        return jax.lax.scan(body, (ws, bs), (agent_actions, joint_actions))[1]

    return env, jax.jit(run)


def _scatter(task, m, actions):
    """numpy reference: sanitise like core.check_actions (non-finite -> 0, clip), scatter by names."""
    a = np.clip(np.where(np.isfinite(actions), actions, 0.0), -1.0, 1.0)
    out = np.zeros(actions.shape[:1] + (m.nu,), np.float32)
    for u, joint in enumerate(_actuated_joints(m)):
        agent = next(i for i, part in enumerate(TASKS[task].partition) if joint in part)
        out[:, u] = a[:, agent, TASKS[task].partition[agent].index(joint)]
    return out


def _run(task, q0, qd0, step0, actions):
    env, fn = _rollout_fn(task)
    m = _model(TASKS[task].brax_env)
    out = fn(jax.random.PRNGKey(0), jnp.asarray(q0, jnp.float32), jnp.asarray(qd0, jnp.float32),
             jnp.asarray(step0, jnp.int32), jnp.asarray(actions, jnp.float32), jnp.asarray(_scatter(task, m, actions)))
    return env, m, jax.tree.map(np.asarray, out)


def _random_start(m, seed):
    rng = np.random.default_rng(seed)
    return (np.asarray(m.qpos0) + rng.uniform(-0.05, 0.05, m.nq)).astype(np.float32), \
        rng.normal(0.0, 0.05, m.nv).astype(np.float32)


@pytest.mark.parametrize("task", ["hopper_3x1", "ant_4x2"])
def test_wrapper_equals_brax_on_scattered_actions_and_obs_slices_match(task):
    env = _env(task)
    m = _model(TASKS[task].brax_env)
    rng = np.random.default_rng(1)
    actions = rng.uniform(-1.5, 1.5, (T, env.num_agents, env.action_dim)).astype(np.float32)
    actions[3, 0, 0], actions[5, -1, 0], actions[7, 1, -1] = np.nan, np.inf, -np.inf  # sanitised, never NaN out
    actions[:, ~env.action_mask] = 0.0
    q0, qd0 = _random_start(m, 2)
    env, m, o = _run(task, q0, qd0, 0, actions)
    # same physics, reward, done as brax on the scattered joint action
    np.testing.assert_array_equal(o["w_q"], o["b_q"])
    np.testing.assert_array_equal(o["w_qd"], o["b_qd"])
    np.testing.assert_array_equal(o["gs"], o["b_obs"])
    np.testing.assert_array_equal(o["r"], np.repeat(o["b_r"][:, None], env.num_agents, 1))
    np.testing.assert_array_equal(o["term"], np.repeat(o["b_done"][:, None] > 0.5, env.num_agents, 1))
    assert not o["trunc"].any()
    for key in ("obs", "gs", "r"):
        assert np.isfinite(o[key]).all(), key
    # every agent's observation is the documented entries of brax's qpos / qvel, zero padded
    for i, layout in enumerate(_expected_obs_layout(task, m)):
        want = np.stack([o["b_q"][:, j] if src == "q" else o["b_qd"][:, j] for src, j in layout], axis=1)
        np.testing.assert_array_equal(o["obs"][:, i, :len(layout)], want)
        assert (o["obs"][:, i, len(layout):] == 0).all()
        assert len(layout) == env.obs_dims[i]


def test_hopper_termination_and_truncation_are_distinct():
    task, max_steps = "hopper_3x1", _env("hopper_3x1").max_steps
    m = _model("hopper")
    zeros = np.zeros((T, 3, 1), np.float32)
    upright_q, still = np.asarray(m.qpos0, np.float32), np.zeros(m.nv, np.float32)
    # upright, three steps before the limit: truncated from step 3 on, never terminated
    _, _, o = _run(task, upright_q, still, max_steps - 3, zeros)
    assert not o["b_done"].any() and not o["term"].any()
    np.testing.assert_array_equal(o["trunc"][:, 0], np.arange(T) >= 2)
    assert (o["trunc"] == o["trunc"][:, :1]).all()
    # tilted past brax's healthy angle (|rooty| < 0.2): brax says done -> terminated, not truncated,
    # also on the step that reaches max_steps (a fall at the limit is terminal)
    tilted = upright_q.copy()
    tilted[_qpos(m, "rooty")] = 0.5
    _, _, o = _run(task, tilted, still, max_steps - 1, zeros)
    assert o["b_done"][0] == 1.0
    np.testing.assert_array_equal(o["term"], np.repeat(o["b_done"][:, None] > 0.5, 3, 1))
    assert o["term"][0].all() and not o["trunc"][0].any()
    np.testing.assert_array_equal(o["trunc"][:, 0], ~o["term"][:, 0])  # past the limit: whichever is not terminal


# ---- through the trainer -----------------------------------------------------------------------
# tiny network, batch and episodes; 2 iterations = one evaluation block
TINY = {"total_steps": 32, "num_envs": 2, "rollout_len": 8, "eval_every": 2, "eval_episodes": 1,
        "hidden": [16], "ppo_epoch": 2, "num_minibatch": 2, "critic_epoch": 1, "env_kwargs": {"max_steps": 20}}


def test_every_algorithm_traces_on_mamujoco():
    """A training iteration (rollout, GAE, actor and critic updates) traces for every algorithm on
    a task whose agents have different observation sizes, with per-agent shapes."""
    from conftest import assert_iteration_traces
    from pemjax.algorithms import algos_for, family_of
    from pemjax.config import load_config

    # tracing a brax step is slow: every on-policy algorithm, and one per off-policy learner kind
    for algo in (*algos_for(True, "onpolicy"), "hatd3", "masac"):
        over = {**TINY, "buffer_size": 64, "replay_batch_size": 8} if family_of(algo) == "offpolicy" else TINY
        assert_iteration_traces(load_config("hopper_3x1", algo, over), 3, 11)


@pytest.mark.slow
@pytest.mark.parametrize("algo", ("happo", "pem_happo", "haa2c", "pem_haa2c", "mappo", "pem_mappo"))
def test_cli_trains_every_algorithm_on_halfcheetah(algo, tmp_path):
    """``make train ENV=halfcheetah_6x1 ALGO=...`` path: the CLI, every algorithm, a tiny budget."""
    import json

    from pemjax.cli import main as cli_main
    over = [f"--set={k}={json.dumps(v)}" for k, v in TINY.items() if k not in ("total_steps", "env_kwargs")]
    rc = cli_main(["train", "--env", "halfcheetah_6x1", "--algo", algo, "--seeds", "2", "--steps", "32",
                   "--out", str(tmp_path), "--no-progress", "--no-plot", "--set", "env_kwargs.max_steps=20", *over])
    assert rc == 0
    (run,) = list(tmp_path.iterdir())
    s = json.loads((run / "summary.json").read_text())
    assert np.isfinite(s["final_eval_return_mean"]) and s["total_steps"] == 32
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert len(rows) == 2 * 2 and all(np.isfinite(r["critic_loss"]) for r in rows)
