"""``pemjax.load_policy``: a finished run's deterministic policy and environment, checked against the
training family's own policy and, through ``examples/evaluate_in_mpe2.py``, inside PettingZoo's mpe2."""
import importlib.util
import json

import jax
import numpy as np
import pytest

import pemjax
from conftest import ROOT
from pemjax.config import ConfigError, load_config
from pemjax.host.runner import run_training

pytest.importorskip("mpe2")


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    cfg = load_config("spread", "happo", {"seeds": 2, "total_steps": 64, "num_envs": 2, "rollout_len": 16,
                                          "hidden": [8], "eval_every": 1, "eval_episodes": 2})
    return run_training(cfg, out_root=tmp_path_factory.mktemp("runs"), progress=False, plot=False)["run_dir"]


def test_load_policy_acts_as_the_trained_family(run):
    import flax.serialization

    from pemjax.train import Engine
    act, env = pemjax.load_policy(run, seed=1)
    assert type(env).__name__ == "SimpleSpread" and env.continuous
    obs, _ = env.reset(jax.random.PRNGKey(3))
    a = np.asarray(act(obs))
    assert a.shape == (env.num_agents, env.action_dim)
    batch = np.stack([obs, obs * 0.5])
    np.testing.assert_allclose(np.asarray(act(batch))[0], a, rtol=1e-5, atol=1e-6)   # a batch of envs too
    raw = flax.serialization.msgpack_restore((run / "params.msgpack").read_bytes())
    cfg = load_config("spread", "happo", {"hidden": [8]})
    family = Engine(cfg).algo
    ref = family.policy(jax.tree_util.tree_map(lambda x: x[1], raw["actor"]), obs[None], None)[0]
    np.testing.assert_allclose(a, np.asarray(ref), rtol=1e-5, atol=1e-6)   # jitted vs eager rounding
    assert not np.allclose(a, np.asarray(pemjax.load_policy(run, seed=0)[0](obs)))   # seed 0 is another policy


def test_load_policy_errors_are_one_line(run, tmp_path):
    with pytest.raises(ConfigError, match="seed 2 is out of range; the run has 2 seeds"):
        pemjax.load_policy(run, seed=2)
    with pytest.raises(ConfigError, match="config.json is missing"):
        pemjax.load_policy(tmp_path)
    (tmp_path / "config.json").write_text((run / "config.json").read_text())
    (tmp_path / "params.msgpack").write_bytes(b"not msgpack")
    with pytest.raises(ConfigError, match="unreadable config.json or params.msgpack"):
        pemjax.load_policy(tmp_path)


def test_the_mpe2_example_scores_the_policy_alike_in_both_simulators(run, tmp_path, capsys):
    spec = importlib.util.spec_from_file_location("evaluate_in_mpe2", ROOT / "examples" / "evaluate_in_mpe2.py")
    ex = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ex)
    assert ex.main([str(run), "--episodes", "3"]) == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    ours, theirs = (float(line.split(k)[1].split()[0].rstrip(",")) for k in ("pemjax ", "mpe2 "))
    assert ours == pytest.approx(theirs, abs=1e-2) and ours < 0, line
    worst = float(line.split("difference ")[1].rstrip(")"))
    assert worst < 1e-2, line
    # a v2 run is not mpe2's task: refused with one line
    v2 = tmp_path / "v2"
    v2.mkdir()
    cfg = json.loads((run / "config.json").read_text())
    cfg["env_kwargs"] = {**cfg["env_kwargs"], "version": "v2"}
    (v2 / "config.json").write_text(json.dumps(cfg))
    (v2 / "params.msgpack").write_bytes((run / "params.msgpack").read_bytes())
    assert ex.main([str(v2)]) == 2
    assert "mpe2 has simple_spread_v3 only" in capsys.readouterr().err
