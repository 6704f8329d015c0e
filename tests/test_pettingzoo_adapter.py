"""to_pettingzoo: PettingZoo's own API test, unpadded spaces, and agreement with the JAX env."""
from __future__ import annotations

import warnings

import gymnasium
import jax
import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

import envs
from envs.wrappers import AutoResetWrapper, EpisodeStatsWrapper
from test_wrappers import ToyEnv


def _api_test_without_warnings(pz_env, num_cycles):
    # parallel_api_test reports several API violations only as warnings; make them failures.
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        parallel_api_test(pz_env, num_cycles=num_cycles)


@pytest.mark.parametrize("continuous", [True, False])
def test_toy_env_passes_parallel_api_test(continuous):
    pz = envs.to_pettingzoo(ToyEnv(continuous=continuous), seed=0)
    _api_test_without_warnings(pz, num_cycles=20)
    assert pz.observation_space("alpha").shape == (3,) and pz.observation_space("beta").shape == (2,)
    if continuous:
        assert pz.action_space("alpha") == gymnasium.spaces.Box(-1.0, 1.0, (2,), np.float32)
        assert pz.action_space("beta") == gymnasium.spaces.Box(-1.0, 1.0, (1,), np.float32)
    else:
        assert pz.action_space("alpha") == gymnasium.spaces.Discrete(3)
        assert pz.action_space("beta") == gymnasium.spaces.Discrete(2)


@pytest.mark.parametrize("continuous", [True, False])
def test_spread_passes_parallel_api_test(continuous):
    pz = envs.to_pettingzoo(envs.make("spread", continuous=continuous), seed=0)
    _api_test_without_warnings(pz, num_cycles=30)
    space = pz.action_space("agent_0")
    assert space == (gymnasium.spaces.Box(0.0, 1.0, (5,), np.float32) if continuous else gymnasium.spaces.Discrete(5))
    assert pz.observation_space("agent_2").shape == (18,)


def test_matches_the_jax_env_step_for_step():
    toy = ToyEnv(continuous=True, max_steps=5)
    pz = envs.to_pettingzoo(toy)
    obs, infos = pz.reset(seed=7)
    # The adapter documents its key chain: split once for the reset, once per step.
    key, sub = jax.random.split(jax.random.PRNGKey(7))
    ref_obs, state = toy.reset(sub)
    assert set(infos) == {"alpha", "beta"}
    rng = np.random.default_rng(0)
    steps = 0
    while pz.agents:
        acts = {"alpha": rng.uniform(-1, 1, 2).astype(np.float32), "beta": rng.uniform(-1, 1, 1).astype(np.float32)}
        for a, i in (("alpha", 0), ("beta", 1)):
            np.testing.assert_allclose(obs[a], np.asarray(ref_obs)[i, :toy.obs_dims[i]], rtol=1e-6)
            assert obs[a].dtype == np.float32 and pz.observation_space(a).contains(obs[a])
        key, sub = jax.random.split(key)
        padded = np.zeros((2, 2), np.float32)
        padded[0], padded[1, :1] = acts["alpha"], acts["beta"]
        ref_obs, state, r, term, trunc, info = toy.step(sub, state, padded)
        obs, rew, terms, truncs, infos = pz.step(acts)
        steps += 1
        np.testing.assert_allclose([rew["alpha"], rew["beta"]], np.asarray(r), rtol=1e-5)
        assert terms == {"alpha": bool(term[0]), "beta": bool(term[1])}
        assert truncs == {"alpha": bool(trunc[0]), "beta": bool(trunc[1])}
        assert float(infos["beta"]["normalized_return"]) == pytest.approx(float(info["normalized_return"]))
        np.testing.assert_allclose(pz.state(), np.asarray(toy.global_state(state)), rtol=1e-6)
    assert 2 <= steps <= 5 and pz.agents == []
    with pytest.raises(RuntimeError, match="reset"):
        pz.step({})


def test_bad_input_is_a_one_line_error():
    pz = envs.to_pettingzoo(ToyEnv(continuous=True))
    pz.reset(seed=0)
    with pytest.raises(ValueError, match="no action for live agent"):
        pz.step({"alpha": np.zeros(2, np.float32)})
    with pytest.raises(ValueError, match="unknown agent"):
        pz.step({"alpha": np.zeros(2), "beta": np.zeros(1), "gamma": np.zeros(1)})
    with pytest.raises(ValueError, match=r"shape \(1,\)"):
        pz.step({"alpha": np.zeros(2), "beta": np.zeros(3)})
    with pytest.raises(ValueError, match="AutoResetWrapper"):
        envs.to_pettingzoo(EpisodeStatsWrapper(AutoResetWrapper(ToyEnv())))
    with pytest.raises(ValueError, match="render_mode"):
        envs.to_pettingzoo(ToyEnv(), render_mode="ansi")


def test_render_rgb_array():
    pz = envs.to_pettingzoo(ToyEnv(), seed=0, render_mode="rgb_array")
    pz.reset()
    frame = pz.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    assert frame.std() > 0  # something was drawn


def test_pettingzoo_render_test_passes_on_the_parallel_to_aec_conversion(monkeypatch):
    """PettingZoo's own render test (every render mode in metadata, "human" included) on the AEC
    view of the adapter; headless here, so "human" draws into matplotlib's Agg backend and the
    adapter warns that no window can be shown."""
    import matplotlib
    import matplotlib.pyplot as plt
    from pettingzoo.test import render_test
    from pettingzoo.utils.conversions import parallel_to_aec

    monkeypatch.setattr(matplotlib, "get_backend", lambda: "agg")
    plt.switch_backend("agg")
    warned = []
    monkeypatch.setattr(gymnasium.logger, "warn", lambda msg, *a, **k: warned.append(msg))
    render_test(lambda render_mode=None: parallel_to_aec(envs.to_pettingzoo(ToyEnv(), seed=0,
                                                                           render_mode=render_mode)))
    assert any("cannot open a window" in w for w in warned)
    # the window holds the frame render() drew
    pz = envs.to_pettingzoo(ToyEnv(), seed=0, render_mode="human")
    pz.reset()
    assert pz.render() is None
    fig, image = pz._window
    assert np.asarray(image.get_array()).shape[2] == 3
    pz.close()
    assert pz._window is None and not plt.fignum_exists(fig.number)
