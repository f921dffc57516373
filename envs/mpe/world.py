"""2-D particle physics of the multi-agent particle environments (mpe2 v3 `World.step`), as pure functions.

Bodies are rows of `[n, 2]` position/velocity arrays; their static properties (size, whether they collide,
whether they move, mass, speed limit) are Python/NumPy constants bound by the scenario, so every function
here is jittable and vmappable over any leading batch of worlds (they only index the last two axes).

Order of one physics step, as in mpe2's `World.step`: control force from the actions plus contact forces from
the positions *before* the step; then `integrate` (position first with the old velocity, then damping, then
force).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

DT = 0.1
DAMPING = 0.25
CONTACT_FORCE = 100.0
CONTACT_MARGIN = 1e-3
SENSITIVITY = 5.0  # mpe2 scales the control by `agent.accel`, 5 when unset (all scenarios here)
N_MOVE = 5  # movement action entries: [no-op, -x, +x, -y, +y]


def to_unit_interval(actions: jax.Array) -> jax.Array:
    """Project actions in [-1, 1] to mpe2's continuous action space [0, 1] (affine, a -> (a + 1) / 2)."""
    return (actions + 1.0) * 0.5


def control_force(actions: jax.Array) -> jax.Array:
    """[..., n, >=5] actions in [-1, 1] -> [..., n, 2] control force.

    mpe2 (continuous): u = sensitivity * [a[2] - a[1], a[4] - a[3]] on the [0, 1] action, so entry 2 pushes +x
    and entry 4 pushes +y; entry 0 (no-op) is ignored.
    """
    unit = to_unit_interval(actions[..., :N_MOVE])
    u = jnp.stack([unit[..., 2] - unit[..., 1], unit[..., 4] - unit[..., 3]], axis=-1)
    return SENSITIVITY * u


def pairwise_delta(pos_a: jax.Array, pos_b: jax.Array) -> jax.Array:
    """[..., n, 2], [..., m, 2] -> [..., n, m, 2]: pos_a[i] - pos_b[j]."""
    return pos_a[..., :, None, :] - pos_b[..., None, :, :]


def norm(delta: jax.Array) -> jax.Array:
    """Euclidean norm over the last axis."""
    return jnp.sqrt(jnp.sum(jnp.square(delta), axis=-1))


def contact_force(pos: jax.Array, size: np.ndarray, collide: np.ndarray) -> jax.Array:
    """[..., n, 2] positions -> [..., n, 2] summed soft contact forces (mpe2 `get_collision_force`).

    For each pair of distinct bodies that both collide:
    f = C * delta / |delta| * k * softplus(-(|delta| - d_min) / k), with delta = p_a - p_b,
    d_min = size_a + size_b, k = contact margin; +f acts on a and -f on b. The softplus never reaches
    exactly 0, so, as in mpe2, distant pairs exert a (vanishingly small) force too. Whether the receiving
    body moves is `integrate`'s business.
    """
    size = np.asarray(size, np.float32)
    collide = np.asarray(collide, bool)
    pair = collide[:, None] & collide[None, :] & ~np.eye(len(size), dtype=bool)
    if not pair.any():  # static: scenarios without colliders skip the n^2 work
        return jnp.zeros_like(pos)
    delta = pairwise_delta(pos, pos)
    dist = norm(delta)
    # The diagonal has dist 0; keep it finite (also for gradients) and zero it through `pair`.
    safe_dist = jnp.where(pair, dist, 1.0)
    d_min = jnp.asarray(size[:, None] + size[None, :])
    penetration = CONTACT_MARGIN * jax.nn.softplus(-(safe_dist - d_min) / CONTACT_MARGIN)
    force = CONTACT_FORCE * delta / safe_dist[..., None] * penetration[..., None]
    return jnp.sum(jnp.where(jnp.asarray(pair)[..., None], force, 0.0), axis=-2)


def integrate(
    pos: jax.Array,
    vel: jax.Array,
    force: jax.Array,
    *,
    mass: np.ndarray | float = 1.0,
    movable: np.ndarray | bool = True,
    max_speed: float | None = None,
) -> tuple[jax.Array, jax.Array]:
    """One step in mpe2 v3's order: pos += vel dt; vel *= 1 - damping; vel += F / m dt; clamp the speed.

    The position moves with the velocity from *before* this step's force (v3 order, not symplectic Euler).
    Immovable bodies keep their state.
    """
    new_pos = pos + vel * DT
    new_vel = vel * (1.0 - DAMPING)
    new_vel = new_vel + (force / jnp.asarray(mass, jnp.float32)[..., None]) * DT
    if max_speed is not None:
        speed = norm(new_vel)[..., None]
        new_vel = jnp.where(speed > max_speed, new_vel / jnp.maximum(speed, 1e-12) * max_speed, new_vel)
    movable = jnp.asarray(movable, bool)[..., None]
    return jnp.where(movable, new_pos, pos), jnp.where(movable, new_vel, vel)


def physics_step(
    pos: jax.Array,
    vel: jax.Array,
    actions: jax.Array,
    *,
    size: np.ndarray,
    collide: np.ndarray,
    mass: np.ndarray | float = 1.0,
    max_speed: float | None = None,
) -> tuple[jax.Array, jax.Array]:
    """Advance agents one step: control force from `actions` ([-1, 1]) + contact forces, then integrate."""
    force = control_force(actions) + contact_force(pos, size, collide)
    return integrate(pos, vel, force, mass=mass, max_speed=max_speed)


def relative_to_self(pos_self: jax.Array, pos_others: jax.Array) -> jax.Array:
    """[..., n, 2], [..., m, 2] -> [..., n, m * 2]: the others' positions in each agent's frame, flattened."""
    rel = -pairwise_delta(pos_self, pos_others)
    return rel.reshape(rel.shape[:-2] + (-1,))


def others_index(n: int) -> np.ndarray:
    """[n, n - 1] int: for agent i, the other agents in increasing index order (how mpe2 lists them)."""
    return np.array([[j for j in range(n) if j != i] for i in range(n)], dtype=np.int32).reshape(n, n - 1)
