"""Render episodes to GIF / PNG with matplotlib (off-screen Agg canvases, no display needed).

Drawing is pluggable per environment: if the (unwrapped) env has a ``draw(ax, state)`` method it
draws one frame on a matplotlib axis; otherwise :func:`draw_particles` draws every row of
``state.p_pos`` as a circle, agents first then landmarks, in MPE's colours. The axis limits are
fixed for the whole episode so the camera does not jump.

    states = rollout_states(env, jax.random.PRNGKey(0))
    render_episode(env, states, "spread.gif")

``python -m envs.render [--env spread] [--out docs/images]`` regenerates the README pictures.
"""
from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path
from typing import Any, Callable, List, Optional, Sequence, Union

import jax
import jax.numpy as jnp
import matplotlib.patches
import numpy as np
# frames are drawn on Agg canvases of their own, not through pyplot, so importing this module
# leaves the user's pyplot backend alone (PettingZoo's render_mode="human" uses it for its window)
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from envs.core import MultiAgentEnv
from envs.mpe.scripted import spread_greedy_policy  # noqa: F401 (re-exported)

AGENT_COLOR = (0.35, 0.35, 0.85)  # mpe2 simple_spread agents
LANDMARK_COLOR = (0.25, 0.25, 0.25)  # mpe2 simple_spread landmarks
Policy = Callable[[jax.Array, jax.Array], jax.Array]  # (key, obs [N, obs_dim]) -> actions
DrawFn = Callable[[Any, Any], None]  # (matplotlib axis, state) -> None


def _unwrap(env: MultiAgentEnv) -> MultiAgentEnv:
    return getattr(env, "unwrapped", env)


def _base_state(env: MultiAgentEnv, state: Any) -> Any:
    return env.unwrap_state(state) if hasattr(env, "unwrap_state") else state


# ---- drawing ------------------------------------------------------------------------------------
def _entity_sizes(env: MultiAgentEnv, num_entities: int) -> np.ndarray:
    spec = getattr(env, "spec", None)
    size = getattr(spec, "size", None)
    if size is not None and len(size) == num_entities:
        return np.asarray(size, float)
    return np.where(np.arange(num_entities) < env.num_agents, 0.15, 0.05)


def draw_particles(env: MultiAgentEnv, ax: Any, state: Any) -> None:
    """Generic frame: circles at ``state.p_pos`` (agents, then landmarks), agent indices on top."""
    if not hasattr(state, "p_pos"):
        raise TypeError(f"{env.name}: cannot draw a {type(state).__name__} (no p_pos field); "
                        f"give the env a draw(ax, state) method or pass render_episode(..., draw=fn)")
    pos = np.asarray(state.p_pos, float)
    sizes = _entity_sizes(env, pos.shape[0])
    n = env.num_agents
    # landmarks below agents, as in mpe2 (it draws entities in order, agents last would hide them)
    for i in list(range(n, pos.shape[0])) + list(range(n)):
        color = AGENT_COLOR if i < n else LANDMARK_COLOR
        ax.add_patch(matplotlib.patches.Circle(pos[i], sizes[i], facecolor=color, edgecolor="black", lw=0.8,
                                               alpha=0.85 if i < n else 1.0, zorder=3 if i < n else 2))
        if i < n:
            ax.text(pos[i, 0], pos[i, 1], str(i), color="white", ha="center", va="center", fontsize=8, zorder=4)


def _extent(states: Sequence[Any]) -> Optional[float]:
    if not hasattr(states[0], "p_pos"):
        return None
    lim = max(float(np.max(np.abs(np.asarray(s.p_pos)))) for s in states)
    return max(1.0, lim + 0.2)


def _frame_drawer(env: MultiAgentEnv, draw: Optional[DrawFn]) -> DrawFn:
    if draw is not None:
        return draw
    own = getattr(env, "draw", None)
    if callable(own):
        return own
    return lambda ax, state: draw_particles(env, ax, state)


def _to_rgb(fig: Any) -> np.ndarray:
    fig.canvas.draw()
    return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()


def _render_frames(env: MultiAgentEnv, states: Sequence[Any], draw: Optional[DrawFn], size_px: int,
                   title: Optional[str]) -> List[np.ndarray]:
    draw_fn = _frame_drawer(env, draw)
    lim = _extent(states)
    dpi = 100
    fig = Figure(figsize=(size_px / dpi, size_px / dpi), dpi=dpi)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    frames = []
    for t, state in enumerate(states):
        ax.clear()
        ax.set_facecolor("white")
        draw_fn(ax, state)
        if lim is not None:
            ax.set_xlim(-lim, lim)
            ax.set_ylim(-lim, lim)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
        step = int(np.asarray(getattr(state, "step", t)))
        label = f"step {step}/{env.max_steps}" if hasattr(env, "max_steps") else f"step {step}"
        ax.text(0.02, 0.98, label, transform=ax.transAxes, ha="left", va="top", fontsize=9, zorder=5)
        ax.set_title(title or env.name, fontsize=10)
        fig.tight_layout(pad=0.3)
        frames.append(_to_rgb(fig))
    return frames


def render_frame(env: MultiAgentEnv, state: Any, draw: Optional[DrawFn] = None, size_px: int = 400) -> np.ndarray:
    """One ``[H, W, 3]`` uint8 frame of ``state`` (wrapped envs and states are accepted)."""
    base = _unwrap(env)
    return _render_frames(base, [_base_state(env, jax.device_get(state))], draw, size_px, None)[0]


# ---- episodes -------------------------------------------------------------------------------------
def _as_state_list(env: MultiAgentEnv, states_or_rollout: Any) -> List[Any]:
    """A list of states, a time-stacked state pytree (leading axis = time), or one state."""
    if isinstance(states_or_rollout, (list, tuple)):
        states = [jax.device_get(s) for s in states_or_rollout]
        if not states:
            raise ValueError("render_episode: got an empty list of states; pass at least one")
        return states
    stacked = jax.device_get(states_or_rollout)
    single = jax.eval_shape(env.reset, jax.random.PRNGKey(0))[1]
    ndims = [np.ndim(x) for x in jax.tree.leaves(stacked)]
    single_ndims = [len(x.shape) for x in jax.tree.leaves(single)]
    if ndims == single_ndims:
        return [stacked]
    if ndims != [d + 1 for d in single_ndims]:
        raise ValueError(f"render_episode: expected {env.name} states (a list, a single state, or a pytree "
                         f"stacked along a leading time axis); got leaves with ndims {ndims}")
    length = jax.tree.leaves(stacked)[0].shape[0]
    return [jax.tree.map(lambda x: x[t], stacked) for t in range(length)]


def filmstrip(frames: Sequence[np.ndarray], max_frames: int = 5) -> np.ndarray:
    """Evenly spaced frames (first and last included) side by side."""
    idx = np.unique(np.linspace(0, len(frames) - 1, min(max_frames, len(frames))).round().astype(int))
    return np.concatenate([frames[i] for i in idx], axis=1)


def render_episode(env: MultiAgentEnv, states_or_rollout: Any, path: Union[str, Path], fps: int = 8,
                   draw: Optional[DrawFn] = None, size_px: int = 400, max_png_frames: int = 5,
                   title: Optional[str] = None) -> Path:
    """Write an episode to ``path``: ``.gif`` -> animation (loops forever); ``.png`` -> the single
    frame, or a filmstrip of up to ``max_png_frames`` evenly spaced frames. ``draw(ax, state)``
    overrides the env's own drawing. Returns the path written."""
    import imageio.v3 as iio

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".gif", ".png"):
        raise ValueError(f"render_episode: path must end in .gif or .png; got {str(path)!r}")
    if fps <= 0:
        raise ValueError(f"render_episode: fps must be positive; got {fps}")
    base = _unwrap(env)
    states = [_base_state(env, s) for s in _as_state_list(env, states_or_rollout)]
    frames = _render_frames(base, states, draw, size_px, title)
    path.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".gif":
        data = iio.imwrite("<bytes>", np.stack(frames), extension=".gif", duration=int(1000 / fps), loop=0)
    else:
        data = iio.imwrite("<bytes>", frames[0] if len(frames) == 1 else filmstrip(frames, max_png_frames),
                           extension=".png")
    # written whole, then renamed over the target: a crash leaves the old file or the new one
    with tempfile.NamedTemporaryFile(dir=path.parent, prefix=f".{path.name}.", delete=False) as f:
        f.write(data)
    os.replace(f.name, path)
    return path


def rollout_states(env: MultiAgentEnv, key: jax.Array, policy: Optional[Policy] = None,
                   steps: Optional[int] = None, state_policy: Optional[Callable[[jax.Array, Any], jax.Array]] = None,
                   memory: Any = None) -> Any:
    """States of one episode, stacked along a leading time axis: the reset state, then one per
    step up to and including the step that ends the episode (at most ``steps``, default
    ``env.max_steps``). ``policy(key, obs) -> actions``, or ``state_policy(key, state) -> actions`` for
    scripted policies that read the true state; default uniform random actions. A policy with a
    memory (a recurrent network): ``memory`` its state at the episode's start and
    ``policy(key, obs, memory) -> (actions, memory)``.
    Wrapped envs are rolled out unwrapped (auto-reset would hide the episode end)."""
    env = _unwrap(env)
    steps = env.max_steps if steps is None else int(steps)
    if steps < 1:
        raise ValueError(f"rollout_states: steps must be >= 1; got {steps}")
    act = (lambda k, obs: env.sample_actions(k)) if policy is None else policy

    @jax.jit
    def run(key):
        k_reset, k_run = jax.random.split(key)
        obs, state = env.reset(k_reset)

        def body(carry, k):
            obs, state, mem = carry
            k_act, k_step = jax.random.split(k)
            if memory is not None:
                action, mem = act(k_act, obs, mem)
            else:
                action = act(k_act, obs) if state_policy is None else state_policy(k_act, state)
            obs, state, _, term, trunc, _ = env.step(k_step, state, action)
            return (obs, state, mem), (state, jnp.any(term | trunc))

        _, (states, done) = jax.lax.scan(body, (obs, state, memory), jax.random.split(k_run, steps))
        states = jax.tree.map(lambda s0, s: jnp.concatenate([s0[None], s]), state, states)
        return states, done

    states, done = jax.device_get(run(key))
    ends = np.flatnonzero(done)
    length = (ends[0] + 1 if ends.size else steps) + 1  # + the reset state
    return jax.tree.map(lambda x: x[:length], states)


def main(argv: Optional[Sequence[str]] = None) -> None:
    from envs import make

    p = argparse.ArgumentParser(description="Render a scripted episode (spread, sar*, protoss_5v5, terran_5v5) "
                                            "to GIF and PNG.")
    p.add_argument("--env", default="spread")
    p.add_argument("--out", default="docs/images")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--random", action="store_true", help="random actions instead of the greedy policy")
    args = p.parse_args(argv)
    env = make(args.env)
    policy, label = None, "random actions"
    if not args.random and args.env == "spread":
        policy, label = spread_greedy_policy(env), "scripted: greedy landmark assignment"
    elif not args.random and args.env.startswith("sar"):
        from envs.sar import scripted_policy
        policy, label = scripted_policy(env), "scripted: scouts sweep, rescuers winch"
    state_policy = None
    if not args.random and hasattr(env, "avail_actions") and args.env.endswith("_5v5"):
        from envs.smac.scripted import focus_fire_policy
        state_policy, label = (lambda k, s: focus_fire_policy(k, env, s)), "scripted: focus fire vs the built-in opponent"
    states = rollout_states(env, jax.random.PRNGKey(args.seed), policy, state_policy=state_policy)
    for ext in (".gif", ".png"):
        out = render_episode(env, states, Path(args.out) / f"{args.env}{ext}", title=f"{args.env} — {label}")
        print(f"wrote {out} ({out.stat().st_size} bytes)")


if __name__ == "__main__":
    main()
