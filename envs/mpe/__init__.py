"""JAX ports of the MPE particle tasks (mpe2's ``simple_spread_v3`` and ``simple_reference_v3``)."""
from envs.mpe.pettingzoo_bridge import env_like, from_pettingzoo
from envs.mpe.reference import ReferenceState, SimpleReference
from envs.mpe.spread import SimpleSpread, SpreadState

__all__ = ["SimpleSpread", "SpreadState", "SimpleReference", "ReferenceState", "from_pettingzoo", "env_like"]
