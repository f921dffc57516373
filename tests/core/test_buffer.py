"""Replay buffer: returns-to-go across auto-resets, next states at truncation, histories, sampling range."""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cpig_jax.core import buffer as replay
from cpig_jax.core.buffer import discounted_returns, make_replay_buffer, nstep_returns
from cpig_jax.core.types import Transition
from envs.core import TimeStep
from tests.toy_env import ToyEnv

pytestmark = pytest.mark.compile_fast  # tests/conftest.py: most XLA optimisations off

GAMMA = 0.5


def run(env, buffer, steps, terminate_at=(), key=0):
    """Step one env (n_envs=1) with zero actions, terminating at the given global step indices."""
    key = jax.random.key(key)
    state, ts = env.reset(key)
    buf = buffer.init()
    history = []
    for i in range(steps):
        actions = jnp.zeros((env.n_agents, env.act_dim)).at[0, 0].set(1.0 if i in terminate_at else 0.0)
        key, k = jax.random.split(key)
        t_ep = state.step
        new_state, new_ts = env.step(state, actions, k)
        batched = jax.tree.map(lambda x: x[None], new_ts)
        step = Transition(ts.global_state[None], ts.obs[None], t_ep[None], actions[None], batched)
        buf = buffer.add(buf, step, GAMMA)
        history.append((ts, new_ts))
        state, ts = new_state, new_ts
    return buf, history


def test_discounted_returns_hand_values():
    r = jnp.array([1.0, 2.0, 3.0, 4.0])
    np.testing.assert_allclose(discounted_returns(r, 0.5), [3.25, 4.5, 5.0, 4.0])


def test_returns_to_go_across_auto_reset():
    env = ToyEnv()
    buffer = make_replay_buffer(env, buffer_size=32, n_envs=1, history_len=2)
    # Episode 1: 4 steps, truncated. Episode 2: terminates at its 2nd step (global step 5). Episode 3 open.
    buf, _ = run(env, buffer, steps=8, terminate_at=(5,))
    rtg = np.asarray(buf.returns_to_go[:8, 0])
    np.testing.assert_allclose(rtg[:4], [3.25, 4.5, 5.0, 4.0])  # rewards 1,2,3,4
    np.testing.assert_allclose(rtg[4:6], [1 + 0.5 * 2, 2.0])  # rewards 1,2 then terminal
    assert np.all(np.isneginf(rtg[6:8]))  # episode still running: never in the reference set
    np.testing.assert_array_equal(np.asarray(buf.truncated[:8, 0]), [0, 0, 0, 1, 0, 0, 0, 0])
    np.testing.assert_array_equal(np.asarray(buf.terminal[:8, 0]), [0, 0, 0, 0, 0, 1, 0, 0])


T_IN_EPISODE = [0, 1, 2, 3, 0, 1, 0, 1]  # episodes: steps 0-3 (truncated), 4-5 (terminal), 6-7 (open)


def test_sample_next_state_and_histories():
    env = ToyEnv()
    buffer = make_replay_buffer(env, buffer_size=32, n_envs=1, history_len=2)
    buf, history = run(env, buffer, steps=8, terminate_at=(5,))
    batch = buffer.sample(buf, jax.random.key(1), 512, GAMMA)
    states, next_states = np.asarray(batch.global_state), np.asarray(batch.next_global_state)
    for t, (ts, new_ts) in enumerate(history[:-1]):
        rows = np.where(np.all(states == np.asarray(ts.global_state), axis=-1))[0]
        assert rows.size > 0, f"slot {t} never sampled"
        np.testing.assert_array_equal(np.asarray(batch.obs)[rows], np.broadcast_to(ts.obs, (rows.size, 2, 4)))
        # The next state is the reached (pre-reset) state: slot t+1 normally, the side table at truncation.
        # After a terminal step it is not needed (no bootstrap), so it is not checked there.
        if not bool(new_ts.terminal):
            np.testing.assert_array_equal(
                next_states[rows], np.broadcast_to(new_ts.final_global_state, (rows.size, 3))
            )
            next_obs = np.asarray(batch.next_obs)[rows]
            np.testing.assert_array_equal(next_obs, np.broadcast_to(new_ts.final_obs, (rows.size, 2, 4)))
        prev = np.asarray(batch.obs_history)[rows, :, 0]
        if T_IN_EPISODE[t] > 0:
            np.testing.assert_array_equal(prev, np.broadcast_to(history[t - 1][0].obs, prev.shape))
        else:  # first step of an episode: the history is zero before it
            assert np.all(prev == 0.0)
        np.testing.assert_array_equal(
            np.asarray(batch.next_obs_history)[rows, :, 0], np.broadcast_to(ts.obs, prev.shape)
        )
        # The episode's end, for the bootstrap of R: episode 1 was truncated after step 3, episode 2
        # terminated.
        if t < 4:
            assert np.all(np.asarray(batch.tail_truncated)[rows])
            np.testing.assert_array_equal(np.asarray(batch.steps_to_tail)[rows], 4 - T_IN_EPISODE[t])
            tail = np.asarray(history[3][1].final_global_state)
            np.testing.assert_array_equal(
                np.asarray(batch.tail_global_state)[rows], np.broadcast_to(tail, (rows.size, 3))
            )
            tail_obs = np.asarray(batch.tail_obs_history)[rows]
            np.testing.assert_array_equal(
                tail_obs[:, :, -1], np.broadcast_to(history[3][1].final_obs, (rows.size, 2, 4))
            )
            np.testing.assert_array_equal(
                tail_obs[:, :, 0], np.broadcast_to(history[3][0].obs, (rows.size, 2, 4))
            )
        elif t < 6:
            assert not np.any(np.asarray(batch.tail_truncated)[rows])
            np.testing.assert_array_equal(np.asarray(batch.steps_to_tail)[rows], 2 - T_IN_EPISODE[t])
    newest = np.asarray(history[-1][0].global_state)
    assert not np.any(np.all(states == newest, axis=-1)), "the newest slot has no next state yet"


def test_rtg_window_wraps_circular_buffer():
    env = ToyEnv()
    buffer = make_replay_buffer(env, buffer_size=10, n_envs=1, history_len=1)
    buf, _ = run(env, buffer, steps=12)  # 3 truncated episodes; slots wrap after 10 writes
    # Slots hold steps 10, 11 (episode 3: t 2, 3) at 0, 1 and steps 2..9 at 2..9.
    np.testing.assert_allclose(
        np.asarray(buf.returns_to_go[:, 0]), [5.0, 4.0, 5.0, 4.0, 3.25, 4.5, 5.0, 4.0, 3.25, 4.5]
    )


def test_buffer_rejects_too_small_capacity():
    with pytest.raises(ValueError, match="2 episodes"):
        make_replay_buffer(ToyEnv(), buffer_size=7, n_envs=1, history_len=1)


def test_nstep_returns_hand_values():
    # gamma 0.5, n 3. Row 0: no episode end -> R = 1 + 0.5*2 + 0.25*3 = 2.75, m 3, discount 0.125.
    # Row 1: truncated at k=1 -> R = 3 + 0.5*4 = 5, m 2, discount 0.25 (a time limit still bootstraps).
    # Row 2: terminal at k=1 -> R = 5, m 2, discount 0. Row 3: terminal at k=0 -> R = 4, m 1, discount 0.
    rewards = jnp.array([[1.0, 2.0, 3.0], [3.0, 4.0, 1.0], [3.0, 4.0, 1.0], [4.0, 1.0, 2.0]])
    terminal = jnp.array([[0, 0, 0], [0, 0, 0], [0, 1, 0], [1, 0, 0]], bool)
    truncated = jnp.array([[0, 0, 0], [0, 1, 0], [0, 0, 1], [0, 0, 1]], bool)
    out = nstep_returns(rewards, terminal, truncated, jnp.asarray(GAMMA))
    np.testing.assert_allclose(out.reward, [2.75, 5.0, 5.0, 4.0])
    np.testing.assert_allclose(out.discount, [0.125, 0.25, 0.0, 0.0])
    np.testing.assert_array_equal(out.steps, [3, 2, 2, 1])


# Episodes of the n-step run: steps 0-3 (truncated), 4-6 (terminates at its 3rd step), 7-10 (truncated),
# 11 open. 3-step pieces by hand (gamma 0.5, rewards 1, 2, 3, 4 per episode):
# t: (R, discount, bootstrap = "slot" k (the state the action at k was taken in) or "final" k (the side
# table's pre-reset state of the truncation at k), or None (terminated: not bootstrapped, not checked)).
NSTEP_EXPECTED = {
    0: (2.75, 0.125, ("slot", 3)),
    1: (2 + 0.5 * 3 + 0.25 * 4, 0.125, ("final", 3)),
    2: (3 + 0.5 * 4, 0.25, ("final", 3)),
    3: (4.0, 0.5, ("final", 3)),
    4: (2.75, 0.0, None),
    5: (2 + 0.5 * 3, 0.0, None),
    6: (3.0, 0.0, None),
    7: (2.75, 0.125, ("slot", 10)),
    8: (4.5, 0.125, ("final", 10)),
}


def test_nstep_sample_across_truncation_and_termination_hand_values():
    env = ToyEnv()
    buffer = make_replay_buffer(env, buffer_size=32, n_envs=1, history_len=2, n_step=3)
    buf, history = run(env, buffer, steps=12, terminate_at=(6,))
    assert np.asarray(buf.truncated[:12, 0]).nonzero()[0].tolist() == [3, 10]
    assert np.asarray(buf.terminal[:12, 0]).nonzero()[0].tolist() == [6]
    batch = buffer.sample(buf, jax.random.key(1), 1024, GAMMA)
    states = np.asarray(batch.global_state)
    for t, (ret, discount, boot) in NSTEP_EXPECTED.items():
        rows = np.where(np.all(states == np.asarray(history[t][0].global_state), axis=-1))[0]
        assert rows.size > 0, f"slot {t} never sampled"
        np.testing.assert_allclose(np.asarray(batch.nstep_reward)[rows], ret, rtol=1e-6)
        np.testing.assert_allclose(np.asarray(batch.nstep_discount)[rows], discount, rtol=1e-6)
        if boot is None:
            continue
        kind, k = boot
        ts, new_ts = history[k]
        want_state = ts.global_state if kind == "slot" else new_ts.final_global_state
        want_obs = ts.obs if kind == "slot" else new_ts.final_obs
        got_hist = np.asarray(batch.nstep_obs_history)[rows]
        np.testing.assert_array_equal(
            np.asarray(batch.nstep_global_state)[rows], np.broadcast_to(want_state, (rows.size, 3))
        )
        np.testing.assert_array_equal(got_hist[:, :, -1], np.broadcast_to(want_obs, (rows.size, 2, 4)))
        before = history[k - 1][0].obs if kind == "slot" else ts.obs  # the history's previous entry
        np.testing.assert_array_equal(got_hist[:, :, 0], np.broadcast_to(before, (rows.size, 2, 4)))
    for t in (9, 10, 11):  # t + 3 is not written yet: never sampled
        assert not np.any(np.all(states == np.asarray(history[t][0].global_state), axis=-1)), t


def test_one_step_nstep_fields_are_the_one_step_fields():
    env = ToyEnv()
    buffer = make_replay_buffer(env, buffer_size=32, n_envs=1, history_len=2)
    buf, _ = run(env, buffer, steps=8, terminate_at=(5,))
    batch = buffer.sample(buf, jax.random.key(1), 256, GAMMA)
    np.testing.assert_array_equal(batch.nstep_reward, batch.reward)
    np.testing.assert_array_equal(batch.nstep_discount, GAMMA * (1.0 - np.asarray(batch.terminal)))
    np.testing.assert_array_equal(batch.nstep_global_state, batch.next_global_state)
    np.testing.assert_array_equal(batch.nstep_obs_history, batch.next_obs_history)


def test_buffer_rejects_bad_n_step():
    for n_step in (0, 16, 2.0):  # capacity 16 steps per env
        with pytest.raises(ValueError, match="n_step"):
            make_replay_buffer(ToyEnv(), buffer_size=16, n_envs=1, history_len=1, n_step=n_step)


# ----- each piece alone, on buffers set by hand -----
def toy_spec(
    capacity=10, n_envs=1, episode_length=4, history_len=2, n_step=1, stored=False
) -> replay.BufferSpec:
    """ToyEnv's spec at sizes below what `make_replay_buffer` allows, to set every slot by hand."""
    env = (StoredObsToyEnv if stored else ToyEnv)(episode_length=episode_length)
    return replay.BufferSpec.for_env(env, capacity, n_envs, history_len, n_step)


def hand_buffer(spec: replay.BufferSpec, **fields) -> replay.BufferState:
    """An empty buffer with the given fields set (arrays, or scalars for head / size)."""
    return replay.init_state(spec).replace(**{k: jnp.asarray(v) for k, v in fields.items()})


def toy_obs(x) -> np.ndarray:
    """ToyEnv's observation of state x: agent 0 sees x[0:2], agent 1 x[2] (padded), then one-hot ids."""
    return np.array([[x[0], x[1], 1.0, 0.0], [x[2], 0.0, 0.0, 1.0]], np.float32)


def slot_states(capacity: int) -> np.ndarray:
    """[C, 1, 3] global state of slot k: (10 k, 10 k + 1, 10 k + 2), so a gathered slot is recognisable."""
    return (10.0 * np.arange(capacity)[:, None, None] + np.arange(3.0)).astype(np.float32)


def test_fill_returns_of_an_episode_ended_across_the_ring_wrap():
    # Episode window of 5 slots up to head 1: slots 7, 8, 9, 0, 1. Env 0: an episode ended at slot 8 (its
    # R already filled, 7.0 and 8.0), the next one runs 9, 0, 1 (t_last = 2) and ends now with rewards 1, 2, 4
    # (gamma 0.5): R = 1 + 0.5 * 2 + 0.25 * 4 = 3, 2 + 0.5 * 4 = 4, 4. Env 1: same rewards, not done.
    spec = toy_spec(episode_length=5, n_envs=2)
    reward = np.zeros((10, 2), np.float32)
    reward[[7, 8, 9, 0, 1]] = [[5.0], [6.0], [1.0], [2.0], [4.0]]
    rtg = np.full((10, 2), -np.inf, np.float32)
    rtg[[7, 8], 0] = [7.0, 8.0]
    buf = hand_buffer(spec, reward=reward, returns_to_go=rtg, head=1)
    out = replay.fill_returns(spec, buf, jnp.array([True, False]), jnp.array([2, 2]), jnp.float32(GAMMA))
    want = rtg.copy()
    want[[9, 0, 1], 0] = [3.0, 4.0, 4.0]
    np.testing.assert_array_equal(out.returns_to_go, want)
    want_last = np.zeros((10, 2), np.int32)
    want_last[[9, 0, 1], 0] = 1  # the episode's last slot
    np.testing.assert_array_equal(out.episode_last, want_last)


# slots 0..9 of the history/next-state tests: episodes 8, 9, 0, 1 | 2, 3, 4 | 5, 6, 7 | 8, 9 (t in episode)
T_SLOTS = np.array([2, 3, 0, 1, 2, 0, 1, 2, 0, 1], np.int32)[:, None]


def test_history_window_zero_before_the_episode_start_and_across_the_wrap():
    spec = toy_spec(history_len=3)
    states = slot_states(10)
    buf = hand_buffer(spec, global_state=states, t_in_episode=T_SLOTS)
    t, col = jnp.array([0, 2, 6]), jnp.zeros(3, jnp.int32)
    got_states, got_obs = replay.history_window(spec, buf, t, col)  # [3, 4, 3], [3, 2, 4, 4]
    zero = np.zeros((2, 4), np.float32)
    want = [  # (history slots, or None where before the episode start) then the next slot
        [8, 9, 0, 1],  # t = 0, third step of the episode that started at slot 8: history wraps the ring
        [None, None, 2, 3],  # t = 2, an episode's first step: the two earlier entries are zero, ids too
        [None, 5, 6, 7],  # t = 6, second step
    ]
    for b, slots in enumerate(want):
        for j, slot in enumerate(slots):
            expected = zero if slot is None else toy_obs(states[slot, 0])
            np.testing.assert_array_equal(got_obs[b, :, j], expected, err_msg=f"sample {b} entry {j}")
        np.testing.assert_array_equal(got_states[b, -2:], states[slots[-2:], 0])


def test_next_state_is_the_following_slot_or_the_side_table_at_a_truncation():
    for stored in (False, True):
        spec = toy_spec(stored=stored)
        states = slot_states(10)
        truncated = np.zeros((10, 1), bool)
        truncated[3] = True  # slot 3 hit the time limit; its reached state is side row 1
        final_ref = np.zeros((10, 1), np.int32)
        final_ref[3] = 1
        final_state = np.zeros((spec.side, 1, 3), np.float32)
        final_state[1] = [7.0, 8.0, 9.0]
        fields = dict(global_state=states, truncated=truncated, final_ref=final_ref, final_state=final_state)
        if stored:  # the stored path reads observations only from `obs` / `final_obs`
            fields["obs"] = np.stack([toy_obs(x[0]) for x in states])[:, None]
            fields["final_obs"] = np.zeros((spec.side, 1, 2, 4), np.float32)
            fields["final_obs"][1] = toy_obs([7.0, 8.0, 9.0])
        buf = hand_buffer(spec, **fields)
        state, obs = replay.next_state(spec, buf, jnp.array([3, 9, 4]), jnp.zeros(3, jnp.int32))
        # truncated slot 3 -> side row 1 (not slot 4); slot 9 -> slot 0 (the ring wraps); slot 4 -> slot 5
        want = np.stack([[7.0, 8.0, 9.0], states[0, 0], states[5, 0]])
        np.testing.assert_array_equal(state, want, err_msg=f"stored={stored}")
        np.testing.assert_array_equal(obs, np.stack([toy_obs(x) for x in want]), err_msg=f"stored={stored}")


def test_write_step_puts_a_truncation_in_the_side_table_and_leaves_the_head():
    spec = toy_spec(n_envs=2)  # side = 10 // 4 + 2 = 4 rows
    buf = hand_buffer(spec, head=4, final_head=np.array([3, 2], np.int32))
    reached = jnp.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    ts = TimeStep(
        obs=jnp.zeros((2, 2, 4)),
        global_state=jnp.zeros((2, 3)),
        reward=jnp.array([0.5, 1.5]),
        terminal=jnp.array([False, False]),
        truncated=jnp.array([True, False]),  # env 0 hit its time limit, env 1 goes on
        final_obs=jnp.zeros((2, 2, 4)),
        final_global_state=reached,
        info={},
    )
    state = jnp.array([[9.0, 9.0, 9.0], [8.0, 8.0, 8.0]])
    out = replay.write_step(
        spec, buf, state, jnp.zeros((2, 2, 4)), jnp.array([3, 1]), jnp.ones((2, 2, 2)), ts
    )
    assert int(out.head) == 4  # `add` moves it, after the returns are filled
    np.testing.assert_array_equal(out.global_state[4], state)
    np.testing.assert_array_equal(out.reward[4], [0.5, 1.5])
    np.testing.assert_array_equal(out.t_in_episode[4], [3, 1])
    np.testing.assert_array_equal(out.final_state[3, 0], [1.0, 2.0, 3.0])  # env 0's row 3
    assert not np.any(out.final_state[:, 1])  # env 1 wrote no side row
    np.testing.assert_array_equal(out.final_ref[4], [3, 2])
    np.testing.assert_array_equal(out.final_head, [0, 2])  # env 0: row 3 + 1 wraps to 0 of 4
    assert np.all(np.isneginf(out.returns_to_go[4]))


def test_nstep_targets_stop_at_a_truncation_and_bootstrap_from_the_side_table():
    # gamma 0.5, n 3, h 2. Slots 8, 9: an episode (t 0, 1) truncated at 9, reached state (7, 8, 9) in side
    # row 0; slots 0, 1, 2, 3: the next one. Rewards 1, 2 | 4, 1, 1, 0.
    spec = toy_spec(n_step=3)
    states = slot_states(10)
    reward = np.zeros((10, 1), np.float32)
    reward[[8, 9, 0, 1, 2]] = [[1.0], [2.0], [4.0], [1.0], [1.0]]
    truncated = np.zeros((10, 1), bool)
    truncated[9] = True
    t_in_episode = np.array([0, 1, 2, 3, 0, 0, 0, 0, 0, 1], np.int32)[:, None]
    final_state = np.zeros((spec.side, 1, 3), np.float32)
    final_state[0] = [7.0, 8.0, 9.0]
    buf = hand_buffer(
        spec,
        global_state=states,
        reward=reward,
        truncated=truncated,
        t_in_episode=t_in_episode,
        final_state=final_state,
    )
    out = replay.nstep_targets(spec, buf, jnp.array([8, 0]), jnp.zeros(2, jnp.int32), jnp.float32(GAMMA), {})
    # t = 8: window 8, 9 (stops at the truncation): R = 1 + 0.5 * 2 = 2, discount 0.25, state: side row 0.
    # t = 0: window 0, 1, 2: R = 4 + 0.5 + 0.25 = 4.75, discount 0.125, state: slot 3.
    np.testing.assert_array_equal(out["nstep_reward"], [2.0, 4.75])
    np.testing.assert_array_equal(out["nstep_discount"], [0.25, 0.125])
    np.testing.assert_array_equal(out["nstep_global_state"], [[7.0, 8.0, 9.0], states[3, 0]])
    hist = np.asarray(out["nstep_obs_history"])  # [2, n_agents, h, obs_dim]: ends at the bootstrap state
    np.testing.assert_array_equal(hist[0].swapaxes(0, 1), [toy_obs(states[9, 0]), toy_obs([7.0, 8.0, 9.0])])
    np.testing.assert_array_equal(hist[1].swapaxes(0, 1), [toy_obs(states[2, 0]), toy_obs(states[3, 0])])


@pytest.mark.parametrize(
    "size,head,expected",
    [
        (6, 6, {0, 1, 2, 3}),  # not wrapped: slots 0..5 written, the newest two (4, 5) skipped
        (10, 3, {5, 6, 7, 8, 9, 0}),  # wrapped: newest 1, 2 skipped, and the oldest h - 1 = 2 (3, 4)
    ],
)
def test_sample_slots_skip_the_newest_n_step_and_after_a_wrap_the_oldest_history(size, head, expected):
    spec = toy_spec(n_envs=2, history_len=3, n_step=2)
    buf = hand_buffer(spec, size=size, head=head)
    t, col = replay.sample_slots(spec, buf, jax.random.key(0), 2000)
    assert set(np.asarray(t).tolist()) == expected
    assert set(np.asarray(col).tolist()) == {0, 1}


def test_buffer_stores_each_step_once():
    # ToyEnv's observations are rebuilt from the state, so a slot holds the state (3 floats, 12 bytes),
    # actions (2 x 2 floats, 16), reward, t_in_episode, returns_to_go, episode_last, final_ref (4 each) and
    # terminal, truncated (1 each): 50 bytes; plus the side table's 16 // 4 + 2 = 6 states (12 bytes each)
    # and final_head, head, size (4 each).
    b = make_replay_buffer(ToyEnv(), buffer_size=16, n_envs=1, history_len=3, n_step=2)
    assert b.bytes_per_seed == 16 * 50 + 6 * 12 + 12 == 884


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(n_envs=0), "n_envs=0: must be an integer >= 1"),
        (dict(buffer_size=14), "buffer holds 7 steps per env; need >= 2 episodes = 8"),
        (dict(history_len=0), "history_len=0: must be >= 1"),
        (dict(n_step=16), r"n_step=16: must be an integer in \[1, 16\)"),
    ],
)
def test_constructor_names_the_bad_size(kwargs, match):
    args = dict(buffer_size=32, n_envs=2, history_len=1, n_step=1) | kwargs
    with pytest.raises(ValueError, match=match):
        make_replay_buffer(ToyEnv(), **args)


# ----- golden: a sampled Batch from a fixed key is bit-identical to the one the pre-refactor code gave -----
GOLDEN = Path(__file__).resolve().parents[1] / "data" / "buffer_golden.npz"
# (history_len, n_step, observations stored): both observation paths, 1-step and n-step windows
GOLDEN_CASES = ((3, 1, False), (3, 3, False), (2, 3, True))


class StoredObsToyEnv(ToyEnv):
    """ToyEnv whose observations the buffer must store (no obs_index), for the `store_obs` path."""

    def __init__(self, episode_length=4):
        super().__init__(episode_length=episode_length)
        self.obs_index = None


def golden_batches() -> dict[str, np.ndarray]:
    """Two envs, 23 steps into a 10-slot-per-env buffer (it wraps twice), terminating env 0 at steps 5 and
    15 and env 1 at steps 9, 17 and 18; then 64 samples from key 7 per case."""
    out = {}
    for history_len, n_step, stored in GOLDEN_CASES:
        env = StoredObsToyEnv() if stored else ToyEnv()
        buffer = make_replay_buffer(env, buffer_size=20, n_envs=2, history_len=history_len, n_step=n_step)
        keys = jax.random.split(jax.random.key(3), 2)
        state, ts = jax.vmap(env.reset)(keys)
        buf = buffer.init()
        step, add = jax.jit(jax.vmap(env.step)), jax.jit(buffer.add)
        for i in range(23):
            terminate = jnp.array([i in (5, 15), i in (9, 17, 18)], jnp.float32)
            actions = jnp.zeros((2, env.n_agents, env.act_dim)).at[:, 0, 0].set(terminate)
            new_state, new_ts = step(state, actions, jax.random.split(jax.random.key(100 + i), 2))
            buf = add(buf, Transition(ts.global_state, ts.obs, state.step, actions, new_ts), GAMMA)
            state, ts = new_state, new_ts
        batch = jax.jit(buffer.sample, static_argnums=2)(buf, jax.random.key(7), 64, GAMMA)
        tag = f"h{history_len}_n{n_step}_{'stored' if stored else 'rebuilt'}"
        for name, leaf in {**vars(batch), **{f"buf_{k}": v for k, v in vars(buf).items()}}.items():
            out[f"{tag}/{name}"] = np.asarray(leaf)
    return out


def test_sampled_batch_is_bit_identical_to_the_golden():
    golden = np.load(GOLDEN)
    got = golden_batches()
    # Fields added after the golden was made (the algorithm registry's episode latent, None here, and the
    # sampled slots' t_in_episode) are new information; every field the golden holds must be unchanged.
    added = {"latent", "t_in_episode", "buf_latent"}
    assert {name.split("/")[1] for name in set(got) - set(golden.files)} <= added
    assert set(golden.files) <= set(got)
    for name in golden.files:
        np.testing.assert_array_equal(got[name], golden[name], err_msg=name, strict=True)


if __name__ == "__main__":  # regenerate the golden (only when the buffer's results are meant to change)
    GOLDEN.parent.mkdir(exist_ok=True)
    np.savez_compressed(GOLDEN, **golden_batches())
