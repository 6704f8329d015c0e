"""Running value normalisation (HARL's ValueNorm: debiased EMA of mean and mean square, β = 0.99999)."""
from __future__ import annotations

import flax.struct
import jax.numpy as jnp

_BETA = 0.99999
_EPS = 1e-5


@flax.struct.dataclass
class ValueNormState:
    mean: jnp.ndarray
    mean_sq: jnp.ndarray
    debias: jnp.ndarray


def valuenorm_init() -> ValueNormState:
    z = jnp.zeros((), jnp.float32)
    return ValueNormState(z, z, z)


def valuenorm_update(s: ValueNormState, x) -> ValueNormState:
    w = _BETA
    return ValueNormState(mean=s.mean * w + jnp.mean(x) * (1 - w),
                          mean_sq=s.mean_sq * w + jnp.mean(x * x) * (1 - w),
                          debias=s.debias * w + (1 - w))


def _stats(s: ValueNormState):
    d = jnp.maximum(s.debias, _EPS)
    mean = s.mean / d
    var = jnp.maximum(s.mean_sq / d - mean * mean, 1e-2)
    return mean, jnp.sqrt(var)


def normalize(s: ValueNormState, x, enabled: bool = True):
    if not enabled:
        return x
    mean, std = _stats(s)
    return (x - mean) / std


def denormalize(s: ValueNormState, x, enabled: bool = True):
    if not enabled:
        return x
    mean, std = _stats(s)
    return x * std + mean
