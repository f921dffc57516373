"""Multi-agent particle environments (mpe2 v3 dynamics) in JAX: Navigation (simple_spread) and Reference
(simple_reference), sharing the particle physics in `envs.mpe.world`."""

from envs.mpe.navigation import Navigation, NavigationState
from envs.mpe.reference import Reference, ReferenceState

__all__ = ["Navigation", "NavigationState", "Reference", "ReferenceState"]
