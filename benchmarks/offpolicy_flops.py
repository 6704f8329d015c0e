"""How much arithmetic HARL's MATD3 settings ask for, from XLA's own count (``cost_analysis``) of one
critic update and one actor update on spread v2, and what sustained rate a 5M-step x 4-seed run in
30 minutes would need. Compiles two functions; runs nothing.

    python benchmarks/offpolicy_flops.py
"""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import jax, jax.numpy as jnp
from pemjax.config import load_config
from pemjax.train import make_env
from pemjax.algorithms.offpolicy import OffPolicy
def fl(f, *a):
    """XLA's flop count of ``jit(f)(*a)`` (no loops inside, so none is under-counted)."""
    ca = jax.jit(f).lower(*a).compile().cost_analysis(); ca = ca[0] if isinstance(ca, list) else ca
    return ca["flops"]
cfg = load_config("spread", "matd3", {"env_kwargs": {"version": "v2", "continuous": True}})
alg = OffPolicy(cfg, make_env(cfg)); L = alg.learner
ls = L.init(jax.random.PRNGKey(0)); tr = alg.transition_like(); B = cfg.replay_batch_size
batch = jax.tree_util.tree_map(lambda x: jnp.zeros((B,) + x.shape, x.dtype), tr)
k = jax.random.PRNGKey(1)
fc = fl(L._critic_step, ls, batch, k); fa = fl(L._actor_step, ls, batch, k)
per_iter = alg.groups * (cfg.policy_freq * fc + fa)
print(f"MATD3 spread v2: critic update {fc/1e9:.3f} GFLOP, actor update (all agents) {fa/1e9:.3f} GFLOP, "
      f"{alg.groups} groups x ({cfg.policy_freq} critic + 1 actor) per {alg.steps_per_iteration} env steps = {per_iter/1e9:.2f} GFLOP per iteration")
steps, seeds = 5e6, 4
total = per_iter * steps / alg.steps_per_iteration * seeds
print(f"5M steps x 4 seeds: {total/1e12:.1f} TFLOP; in 1800 s that is {total/1800/1e9:.0f} GFLOP/s sustained")
