"""pemjax: pure-JAX multi-agent PPO with Policy Entropy Manipulation."""
from pemjax.core.pem import (
    PEM_MODES,
    PEM_ROLES,
    PEMGradientState,
    PEMState,
    combine_pem_gradient,
    entropy_term,
    pem_finite,
    pem_gradient,
    pem_init,
    pem_update,
)

__all__ = [
    "PEM_MODES",
    "PEM_ROLES",
    "PEMGradientState",
    "PEMState",
    "combine_pem_gradient",
    "entropy_term",
    "pem_finite",
    "pem_gradient",
    "pem_init",
    "pem_update",
    "load_policy",
]


def __getattr__(name):
    # load_policy needs the config, the engine and the environments: imported on first use, so that
    # ``from pemjax import pem_update`` stays light
    if name == "load_policy":
        from pemjax.policy import load_policy
        return load_policy
    raise AttributeError(f"module 'pemjax' has no attribute {name!r}")
