"""render_episode / rollout_states write valid images and honour an env's own draw()."""
from __future__ import annotations

import imageio.v3 as iio
import jax
import numpy as np
import pytest

import envs
from envs.mpe.scripted import spread_greedy_policy
from envs.render import render_episode, rollout_states
from envs.wrappers import wrap_for_training
from test_wrappers import ToyEnv

AGENT_RGB = np.array([0.35, 0.35, 0.85]) * 255


def _has_color(img: np.ndarray, rgb: np.ndarray, tol: float = 40) -> bool:
    return bool(np.any(np.all(np.abs(img[..., :3].astype(float) - rgb) < tol, axis=-1)))


def test_rollout_states_stops_at_the_episode_end():
    toy = ToyEnv(max_steps=6)
    states = rollout_states(toy, jax.random.PRNGKey(0), steps=20)
    counts = np.asarray(states.count)
    np.testing.assert_array_equal(counts, np.arange(len(counts)))  # reset state, then one per step
    last = jax.tree.map(lambda x: x[-1], states)
    assert counts[-1] == min(int(last.terminate_at), 6)


def test_gif_and_png_of_a_wrapped_toy_env(tmp_path):
    toy = ToyEnv(max_steps=6)
    states = rollout_states(wrap_for_training(toy), jax.random.PRNGKey(1))
    n = len(np.asarray(states.count))
    gif = render_episode(toy, states, tmp_path / "toy.gif", size_px=160)
    frames = iio.imread(gif, index=None)
    assert frames.shape[0] == n and frames.shape[1:3] == (160, 160)
    assert _has_color(frames[0], AGENT_RGB)
    assert not np.array_equal(frames[0], frames[-1])  # agents moved and the step counter changed
    png = render_episode(toy, states, tmp_path / "toy.png", size_px=160, max_png_frames=3)
    strip = iio.imread(png)
    assert strip.shape[:2] == (160, 3 * 160)
    one = render_episode(toy, jax.tree.map(lambda x: x[0], states), tmp_path / "one.png", size_px=160)
    assert iio.imread(one).shape[:2] == (160, 160)


def test_env_draw_method_is_used(tmp_path):
    calls = []

    class Custom(ToyEnv):
        def draw(self, ax, state):
            calls.append(int(state.count))
            ax.add_patch(__import__("matplotlib").patches.Rectangle((-0.5, -0.5), 1, 1, color=(1.0, 0.0, 0.0)))

    env = Custom()
    _, s0 = env.reset(jax.random.PRNGKey(0))
    img = iio.imread(render_episode(env, [s0, s0], tmp_path / "c.png", size_px=120))
    assert calls == [0, 0]
    assert _has_color(img, np.array([255.0, 0.0, 0.0]), tol=10)
    assert not _has_color(img, AGENT_RGB)


def test_bad_path_and_undrawable_state(tmp_path):
    toy = ToyEnv()
    _, s0 = toy.reset(jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match=".gif or .png"):
        render_episode(toy, [s0], tmp_path / "x.mp4")

    with pytest.raises(TypeError, match="draw"):
        render_episode(toy, [{"count": 0}], tmp_path / "x.png")


def test_spread_scripted_policy_beats_random():
    # The picture policy must actually cover landmarks: final global reward better than random.
    env = envs.make("spread")
    scripted = rollout_states(env, jax.random.PRNGKey(0), spread_greedy_policy(env))
    random = rollout_states(env, jax.random.PRNGKey(0))

    def coverage(states):
        last = np.asarray(states.p_pos[-1])
        a, lm = last[:3], last[3:]
        return np.sum(np.min(np.linalg.norm(a[:, None] - lm[None], axis=-1), axis=0))

    assert len(np.asarray(scripted.step)) == 26
    assert coverage(scripted) < 0.5 * coverage(random)
