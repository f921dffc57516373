"""Replay buffer that stores each env step once, in JAX.

Hand-written rather than flashbax: CPIG needs (a) each transition's discounted return-to-go, filled in
when its episode ends (across auto-resets), (b) per-agent observation histories rebuilt at sampling time
and cut at episode starts, and (c) next observations taken from the following slot rather than stored a
second time. Flashbax's item/trajectory buffers store what they are given and have no hook for (a)-(c).
Its pattern is kept: `BufferSpec` (a frozen dataclass) holds the static sizes; the pieces (`init_state`,
`write_step`, `fill_returns`, `add`, `next_state`, `history_window`, `nstep_targets`, `sample_slots`,
`sample`) are pure module-level functions of (spec, ...), each tested alone; `make_replay_buffer` checks
the sizes and returns them bound to the spec.

Layout (per seed): arrays of shape [capacity_per_env, n_envs, ...], written together at `head`.
- `global_state[t]` is the state the action at t was taken in; agent observations are rebuilt from it
  through the env's `obs_index` (or stored in `obs` when the env's observations are not slices of it).
- The next state of slot t is slot t+1, except at a time-limit truncation, where the reached (pre-reset)
  state lives in a small side table `final_state`, referenced by `final_ref[t]`. Truncations are at least
  one episode apart, so `capacity / episode_length + 1` side slots per env can never be overwritten while a
  slot that refers to them is alive. Terminal steps need no next state (their bootstrap is zeroed).
- `returns_to_go[t]` is -inf until the episode of t ends, so it never passes R >= Q before it is known;
  `episode_last[t]` then points at the episode's last slot, so a sample can carry the state its episode was
  truncated in (R of a truncated episode misses its tail, while Q bootstraps through time limits).
- n-step TD targets (HATD3 / HASAC, `n_step` > 1) are rebuilt at sampling time from the stored steps, so
  nothing extra is stored per step: for a sampled t, the m = min(n, steps to its episode's end) rewards,
  the discount gamma^m (0 if the episode terminated within them) and the state reached after them. Only
  slots t whose t + n is written are sampled (the newest n slots are skipped; n = 1 is today's rule), so a
  window is never cut by the write head and never bootstraps from an unwritten slot.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from cpig_jax.core.types import Batch, Transition
from envs.core import MultiAgentEnv, TimeStep

NOT_YET = -jnp.inf  # returns_to_go of a transition whose episode has not ended yet


@struct.dataclass
class BufferState:
    global_state: jax.Array  # [C, E, state_dim]
    obs: jax.Array  # [C, E, n_agents, obs_dim], or [C, E, 0] when rebuilt from global_state
    actions: jax.Array  # [C, E, n_agents, act_dim]
    reward: jax.Array  # [C, E]
    terminal: jax.Array  # [C, E] bool
    truncated: jax.Array  # [C, E] bool
    t_in_episode: jax.Array  # [C, E] int32, env step index of t within its episode
    returns_to_go: jax.Array  # [C, E] float32
    episode_last: jax.Array  # [C, E] int32, slot of the last step of t's episode (once it has ended)
    final_ref: jax.Array  # [C, E] int32, side-table row of the reached state where truncated
    final_state: jax.Array  # [S, E, state_dim]
    final_obs: jax.Array  # [S, E, n_agents, obs_dim] or [S, E, 0]
    final_head: jax.Array  # [E] int32, next side-table row per env
    head: jax.Array  # [] int32, next slot to write
    size: jax.Array  # [] int32, slots written so far (<= C)
    latent: Any = None  # pytree of [C, E, ...]: the episode latents (None: the algorithm has none)


class NStep(NamedTuple):
    reward: jax.Array  # [B] discounted reward sum over the m steps
    discount: jax.Array  # [B] gamma^m, 0 where terminated within them
    steps: jax.Array  # [B] int32: m


def nstep_returns(rewards: jax.Array, terminal: jax.Array, truncated: jax.Array, gamma: jax.Array) -> NStep:
    """n-step return pieces from the n steps t .. t+n-1 that follow a sample ([B, n] each, oldest first).

    The window stops at the first step that ends an episode (terminal or truncated), inclusive: m = 1 + the
    index of that step, or n; R = sum_{k<m} gamma^k r_{t+k}; discount = gamma^m, times 0 when the step that
    ended it was terminal (a time-limit truncation still bootstraps).
    """
    n = rewards.shape[-1]
    done = jnp.logical_or(terminal, truncated)
    ended_before = jnp.cumsum(done, axis=-1) - done  # episode ends strictly before step k
    alive = (ended_before == 0).astype(rewards.dtype)  # step k belongs to t's episode
    powers = jnp.cumprod(jnp.concatenate([jnp.ones((1,)), jnp.full((n,), gamma)]).astype(rewards.dtype))
    steps = jnp.sum(alive, axis=-1).astype(jnp.int32)
    terminated = jnp.any(jnp.logical_and(alive > 0, terminal), axis=-1)
    reward = jnp.sum(alive * powers[:n] * rewards, axis=-1)
    return NStep(reward, jnp.where(terminated, 0.0, powers[steps]), steps)


def discounted_returns(rewards: jax.Array, gamma: jax.Array) -> jax.Array:
    """Reverse discounted cumulative sum along axis 0: R_t = r_t + gamma R_{t+1}, over the whole window."""

    def combine(later, earlier):  # elements are affine maps x -> a x + b applied from the end
        a_l, b_l = later
        a_e, b_e = earlier
        return a_l * a_e, b_e + a_e * b_l

    a = jnp.broadcast_to(gamma, rewards.shape).astype(rewards.dtype)
    _, returns = jax.lax.associative_scan(combine, (a, rewards), reverse=True)
    return returns


# ----- the static spec, and the pure pieces over it that `make_replay_buffer` binds (flashbax style) -----
@dataclass(frozen=True)
class BufferSpec:
    """The static sizes of one buffer; every piece below takes it as its first argument (never traced)."""

    capacity: int  # C: slots per env
    n_envs: int  # E
    episode_length: int  # L: the returns-to-go window reaches this many slots back
    history_len: int  # h: observation history length of a sample
    n_step: int  # length of the n-step TD windows (1 = 1-step targets)
    n_agents: int
    obs_dim: int
    act_dim: int
    state_dim: int
    # rebuilds [..., n_agents, obs_dim] observations from [..., state_dim] global states (the env's
    # `obs_from_global`); None where observations are not slices of the state and are stored instead
    obs_from_global: Callable[[jax.Array], jax.Array] | None = None
    # shapes (a pytree of jax.ShapeDtypeStruct) of ONE env's episode latent (`Algorithm.episode_start`),
    # stored once per step; None stores nothing
    latent: Any = None

    @classmethod
    def for_env(
        cls, env: MultiAgentEnv, capacity: int, n_envs: int, history_len: int, n_step: int, latent: Any = None
    ) -> BufferSpec:
        """The spec of `env`'s buffer with these sizes (unchecked: `make_replay_buffer` checks them)."""
        return cls(
            capacity=capacity,
            n_envs=n_envs,
            episode_length=env.episode_length,
            history_len=history_len,
            n_step=n_step,
            n_agents=env.n_agents,
            obs_dim=env.obs_dim,
            act_dim=env.act_dim,
            state_dim=env.state_dim,
            obs_from_global=None if env.obs_index is None else env.obs_from_global,
            latent=latent,
        )

    @property
    def store_obs(self) -> bool:
        return self.obs_from_global is None

    @property
    def obs_shape(self) -> tuple[int, ...]:
        """Trailing shape of `BufferState.obs` per slot: empty (0,) when observations are rebuilt."""
        return (self.n_agents, self.obs_dim) if self.store_obs else (0,)

    @property
    def side(self) -> int:
        """Side-table rows per env (`side_rows`)."""
        return side_rows(self.capacity, self.episode_length)


def side_rows(capacity: int, episode_length: int) -> int:
    """Side-table rows per env: truncations are >= L slots apart, so C // L + 2 rows outlive every slot that
    refers to them."""
    return capacity // episode_length + 2


def init_state(spec: BufferSpec) -> BufferState:
    """An empty buffer: zeros, returns-to-go NOT_YET, head and size 0."""
    c, e = spec.capacity, spec.n_envs
    zeros = lambda *shape, dtype=jnp.float32: jnp.zeros(shape, dtype)
    return BufferState(
        global_state=zeros(c, e, spec.state_dim),
        obs=zeros(c, e, *spec.obs_shape),
        actions=zeros(c, e, spec.n_agents, spec.act_dim),
        reward=zeros(c, e),
        terminal=zeros(c, e, dtype=bool),
        truncated=zeros(c, e, dtype=bool),
        t_in_episode=zeros(c, e, dtype=jnp.int32),
        returns_to_go=jnp.full((c, e), NOT_YET, jnp.float32),
        episode_last=zeros(c, e, dtype=jnp.int32),
        final_ref=zeros(c, e, dtype=jnp.int32),
        final_state=zeros(spec.side, e, spec.state_dim),
        final_obs=zeros(spec.side, e, *spec.obs_shape),
        final_head=zeros(e, dtype=jnp.int32),
        head=jnp.zeros((), jnp.int32),
        size=jnp.zeros((), jnp.int32),
        latent=jax.tree.map(lambda x: zeros(c, e, *x.shape, dtype=x.dtype), spec.latent),
    )


def write_step(
    spec: BufferSpec,
    buf: BufferState,
    global_state: jax.Array,
    obs: jax.Array,
    t_in_episode: jax.Array,
    actions: jax.Array,
    timestep: TimeStep,
) -> BufferState:
    """Write one vector step at slot `head` (head itself does not move), its returns-to-go NOT_YET.

    Where the step was truncated, the reached (pre-reset) state goes to the env's next side-table row, which
    slot `head` refers to through `final_ref`.
    """
    h, truncated = buf.head, timestep.truncated
    rows, side_row = jnp.arange(spec.n_envs), buf.final_head
    final_state = buf.final_state.at[side_row, rows].set(
        jnp.where(truncated[:, None], timestep.final_global_state, buf.final_state[side_row, rows])
    )
    final_obs = buf.final_obs
    if spec.store_obs:
        keep = buf.final_obs[side_row, rows]
        final_obs = final_obs.at[side_row, rows].set(
            jnp.where(truncated[:, None, None], timestep.final_obs, keep)
        )
    return buf.replace(
        global_state=buf.global_state.at[h].set(global_state),
        obs=buf.obs.at[h].set(obs) if spec.store_obs else buf.obs,
        actions=buf.actions.at[h].set(actions),
        reward=buf.reward.at[h].set(timestep.reward),
        terminal=buf.terminal.at[h].set(timestep.terminal),
        truncated=buf.truncated.at[h].set(truncated),
        t_in_episode=buf.t_in_episode.at[h].set(t_in_episode.astype(jnp.int32)),
        returns_to_go=buf.returns_to_go.at[h].set(NOT_YET),
        final_ref=buf.final_ref.at[h].set(side_row),
        final_state=final_state,
        final_obs=final_obs,
        final_head=jnp.where(truncated, (side_row + 1) % spec.side, side_row),
    )


def fill_returns(
    spec: BufferSpec, buf: BufferState, done: jax.Array, t_last: jax.Array, gamma: jax.Array
) -> BufferState:
    """Fill returns-to-go and `episode_last` of the episodes that the step at slot `head` ended.

    The episode window is the last L slots up to `head` (oldest first, wrapping around the ring); of an env
    whose step ended its episode (`done`), the slots at most `t_last` (the step's index in its episode) back
    belong to it and get R_t = sum_k gamma^k r_{t+k} up to the end; every other slot keeps its values.
    """
    back = jnp.arange(spec.episode_length - 1, -1, -1)  # steps back from head, oldest first
    slots = (buf.head - back) % spec.capacity
    rewards = buf.reward[slots]  # [L, E]
    in_episode = back[:, None] <= t_last[None, :]  # [L, E]
    returns = discounted_returns(jnp.where(in_episode, rewards, 0.0), gamma)
    write = jnp.logical_and(in_episode, done[None, :])
    rtg = buf.returns_to_go.at[slots].set(jnp.where(write, returns, buf.returns_to_go[slots]))
    last = buf.episode_last.at[slots].set(jnp.where(write, buf.head, buf.episode_last[slots]))
    return buf.replace(returns_to_go=rtg, episode_last=last)


def add(spec: BufferSpec, buf: BufferState, transition: Transition, gamma: jax.Array) -> BufferState:
    """Write one vector step (and its episode latent), fill returns-to-go of the episodes it ended, then move
    the head."""
    tr = transition
    buf = write_step(spec, buf, tr.global_state, tr.obs, tr.t_in_episode, tr.actions, tr.timestep)
    buf = buf.replace(latent=jax.tree.map(lambda b, x: b.at[buf.head].set(x), buf.latent, tr.latent))
    buf = fill_returns(spec, buf, tr.timestep.done, tr.t_in_episode, gamma)
    return buf.replace(head=(buf.head + 1) % spec.capacity, size=jnp.minimum(buf.size + 1, spec.capacity))


def observations(spec: BufferSpec, states: jax.Array, stored_obs: jax.Array) -> jax.Array:
    """[..., n_agents, obs_dim] observations of gathered slots: stored ones, or rebuilt from their states."""
    return stored_obs if spec.store_obs else spec.obs_from_global(states)


def next_state(
    spec: BufferSpec, buf: BufferState, t: jax.Array, col: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """The state reached from slot t of env `col` ([B, state_dim]) and its observations ([B, n_agents,
    obs_dim]): slot t+1 (wrapping), except after a truncation: there, the side table's pre-reset state."""
    following = (t + 1) % spec.capacity
    truncated = buf.truncated[t, col]
    final_row = buf.final_ref[t, col]
    state = jnp.where(truncated[:, None], buf.final_state[final_row, col], buf.global_state[following, col])
    obs = observations(spec, state, buf.obs[following, col])
    if spec.store_obs:
        obs = jnp.where(truncated[:, None, None], buf.final_obs[final_row, col], obs)
    return state, obs


def history_window(
    spec: BufferSpec, buf: BufferState, t: jax.Array, col: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """States [B, h+1, S] and observations [B, n_agents, h+1, obs_dim] at times t-h+1 .. t, t+1.

    Time t+1 is `next_state`. Observations before the episode start of t are zero (its states are left as
    gathered: only the last two, t and t+1, are read).
    """
    offsets = jnp.arange(-(spec.history_len - 1), 1)  # entry j is at time t + offsets[j]
    slots = (t[:, None] + offsets[None, :]) % spec.capacity  # [B, h]
    states = buf.global_state[slots, col[:, None]]
    obs = observations(spec, states, buf.obs[slots, col[:, None]])  # [B, h, n_agents, obs_dim]
    valid = (-offsets)[None, :] <= buf.t_in_episode[t, col][:, None]  # same episode as t
    obs = jnp.where(valid[:, :, None, None], obs, 0.0)
    reached_state, reached_obs = next_state(spec, buf, t, col)
    states = jnp.concatenate([states, reached_state[:, None]], axis=1)
    obs = jnp.concatenate([obs, reached_obs[:, None]], axis=1)
    return states, jnp.swapaxes(obs, 1, 2)


def nstep_targets(
    spec: BufferSpec, buf: BufferState, t: jax.Array, col: jax.Array, gamma: jax.Array, one_step: dict
) -> dict:
    """The n-step target fields of `Batch` for slots t; with n_step = 1 they are the 1-step `one_step` ones.

    The window t .. t+n-1 stops at its episode's end (`nstep_returns`); the bootstrap state is the one
    reached from the window's last step.
    """
    if spec.n_step == 1:
        discount = gamma * (1.0 - one_step["terminal"].astype(one_step["reward"].dtype))
        return dict(
            nstep_reward=one_step["reward"],
            nstep_discount=discount,
            nstep_global_state=one_step["next_global_state"],
            nstep_obs_history=one_step["next_obs_history"],
        )
    slots = (t[:, None] + jnp.arange(spec.n_step)[None, :]) % spec.capacity  # [B, n]
    cols = col[:, None]
    ret = nstep_returns(buf.reward[slots, cols], buf.terminal[slots, cols], buf.truncated[slots, cols], gamma)
    states, obs = history_window(spec, buf, (t + ret.steps - 1) % spec.capacity, col)
    return dict(
        nstep_reward=ret.reward,
        nstep_discount=ret.discount,
        nstep_global_state=states[:, -1],
        nstep_obs_history=obs[:, :, 1:],
    )


def sample_slots(
    spec: BufferSpec, buf: BufferState, key: jax.Array, batch_size: int
) -> tuple[jax.Array, jax.Array]:
    """(slot t [B], env col [B]), uniform over the written slots whose windows are whole.

    The newest n_step slots are skipped (their n-step window is not written yet); once the ring has wrapped,
    so are the oldest history_len - 1 (their history slots now hold the newest data).
    """
    limit = jnp.where(buf.size < spec.capacity, buf.size, buf.size - spec.history_len + 1)
    # The env column in [0, n_envs) and the steps back in [n_step, max(limit, n_step + 1)) in ONE vmapped
    # randint: the same numbers as drawing each with its own split key, one set of threefry kernels for both.
    low = jnp.array([0, spec.n_step])
    high = jnp.stack([jnp.asarray(spec.n_envs), jnp.maximum(limit, spec.n_step + 1)])
    draw = lambda k, lo, hi: jax.random.randint(k, (batch_size,), lo, hi)
    col, back = jax.vmap(draw)(jax.random.split(key), low, high)
    return (buf.head - 1 - back) % spec.capacity, col


def sample(spec: BufferSpec, buf: BufferState, key: jax.Array, batch_size: int, gamma: jax.Array) -> Batch:
    """A `Batch` of `batch_size` slots drawn by `sample_slots`: their windows, tails and n-step pieces."""
    t, col = sample_slots(spec, buf, key, batch_size)
    states, obs = history_window(spec, buf, t, col)
    # The episode's end, for bootstrapping the return-to-go of truncated episodes (reference §1.5, choice).
    last = buf.episode_last[t, col]
    tail_states, tail_obs = history_window(spec, buf, last, col)
    steps_to_tail = (buf.t_in_episode[last, col] + 1 - buf.t_in_episode[t, col]).astype(jnp.float32)
    fields = dict(
        obs_history=obs[:, :, :-1],
        next_obs_history=obs[:, :, 1:],
        global_state=states[:, -2],
        next_global_state=states[:, -1],
        actions=buf.actions[t, col],
        reward=buf.reward[t, col],
        terminal=buf.terminal[t, col],
        truncated=buf.truncated[t, col],
        returns_to_go=buf.returns_to_go[t, col],
        tail_obs_history=tail_obs[:, :, 1:],
        tail_global_state=tail_states[:, -1],
        steps_to_tail=steps_to_tail,
        tail_truncated=buf.truncated[last, col],
        t_in_episode=buf.t_in_episode[t, col],
        latent=jax.tree.map(lambda b: b[t, col], buf.latent),
    )
    return Batch(**fields, **nstep_targets(spec, buf, t, col, jnp.asarray(gamma, jnp.float32), fields))


_SIDE_FIELDS = ("final_state", "final_obs")  # [S, E, ...]; final_head, head and size have no slot axis
_UNSLOTTED = ("final_head", "head", "size")


def resize(buf: BufferState, capacity: int, side: int) -> BufferState:
    """One seed's buffer with `capacity` slots per env and `side` side-table rows (`side_rows`).

    Only for a buffer that has never wrapped and stays unfilled, `head == size < capacity` before and
    after (the caller checks, see `never_wrapped`): slots 0..size-1 and the side rows in use are kept, the
    rest is what `init_state` puts there. A buffer sampled while unfilled draws the same slots whatever
    its capacity, so the result is exactly the state a `capacity`-slot buffer would be in after the same
    steps (this is how a checkpoint whose buffer was capped at another run length, see
    `Config.replay_capacity`, is restored: `checkpoint.restore`)."""

    def fit(x: jax.Array, rows: int, fill: float) -> jax.Array:
        if rows <= x.shape[0]:
            return x[:rows]
        return jnp.concatenate([x, jnp.full((rows - x.shape[0], *x.shape[1:]), fill, x.dtype)])

    changes = {}
    for field in dataclasses.fields(buf):
        name, value = field.name, getattr(buf, field.name)
        if name in _UNSLOTTED:
            continue
        rows = side if name in _SIDE_FIELDS else capacity
        fill = NOT_YET if name == "returns_to_go" else 0
        changes[name] = jax.tree.map(lambda x, rows=rows, fill=fill: fit(x, rows, fill), value)
    return buf.replace(**changes)


def never_wrapped(buf: BufferState, capacity: int, side: int) -> bool:
    """Whether `resize(buf, capacity, side)` is exact: every buffer (a leading run axis is fine) has
    written its slots in order from 0 without filling, and fits the new sizes unfilled."""
    size, head = np.asarray(buf.size), np.asarray(buf.head)
    old = buf.global_state.shape[-3]  # [..., C, E, state_dim]
    return bool(
        np.all(size == head)
        and np.all(size < old)
        and np.all(size < capacity)
        and np.all(np.asarray(buf.final_head) < side)
    )


# ----- the constructor -----
class ReplayBuffer(NamedTuple):
    """The pure functions of one buffer, bound to its spec (flashbax style)."""

    init: Callable[[], BufferState]
    # (buf, Transition, gamma) -> buf
    add: Callable[..., BufferState]
    # (buf, key, batch_size, gamma) -> Batch
    sample: Callable[..., Batch]
    capacity_per_env: int
    n_envs: int
    bytes_per_seed: int
    spec: BufferSpec


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def make_replay_buffer(
    env: MultiAgentEnv, buffer_size: int, n_envs: int, history_len: int, n_step: int = 1, latent: Any = None
) -> ReplayBuffer:
    """Check the sizes (ValueError naming the numbers, here rather than inside a trace), bind the spec and
    return the buffer's pure functions.

    `buffer_size` is shared by the `n_envs` envs (each gets buffer_size // n_envs slots, at least two
    episodes); `n_step` (static) sets the length of the n-step TD windows that `sample` returns.
    `latent`: the shapes (a pytree of jax.ShapeDtypeStruct) of ONE env's episode latent, stored once per
    step when the algorithm has one (`Algorithm.episode_start`); None stores nothing.
    """
    if not _is_int(n_envs) or n_envs < 1:
        raise ValueError(f"n_envs={n_envs!r}: must be an integer >= 1")
    capacity = buffer_size // n_envs
    length = env.episode_length
    if capacity < 2 * length:
        raise ValueError(f"buffer holds {capacity} steps per env; need >= 2 episodes = {2 * length}")
    if history_len < 1:
        raise ValueError(f"history_len={history_len}: must be >= 1")
    if not _is_int(n_step) or not 1 <= n_step < capacity:
        raise ValueError(f"n_step={n_step!r}: must be an integer in [1, {capacity}) (steps per env)")
    spec = BufferSpec.for_env(env, capacity, n_envs, history_len, n_step, latent)
    init = functools.partial(init_state, spec)
    nbytes = sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(jax.eval_shape(init)))
    bound = lambda fn: functools.partial(fn, spec)
    return ReplayBuffer(init, bound(add), bound(sample), capacity, n_envs, nbytes, spec)
