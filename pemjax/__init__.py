"""pemjax: pure-JAX multi-agent PPO with Policy Entropy Manipulation."""
from pemjax.pem import (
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
]
