"""SequenceReplay: consecutive transitions in insertion order, across the ring buffer's wrap and
never across the write cursor; time-major shapes; checkpoint round trip.

Every stored transition i carries its insertion index in every field, so a sampled sequence can be
checked against the insertion order directly.
"""

from __future__ import annotations

import numpy as np
import pytest

from hmp.replay import FIELDS, SequenceReplay

OBS, ACT, SEQ = 3, 2, 4


def transition(i):
    return {
        "obs": np.full(OBS, i) + np.arange(OBS) * 0.25,
        "action": -np.full(ACT, i) - np.arange(ACT) * 0.5,
        "reward": i,
        "discount": float(i % 3 != 0),
        "end": float(i % 5 == 4),
        "next_obs": np.full(OBS, i + 1) + np.arange(OBS) * 0.25,
        "behaviour_log_prob": -0.5 * i,
    }


# The first coordinate of every field as a (vectorised) function of the insertion index.
FIRST = {
    "obs": lambda i: i,
    "action": lambda i: -i,
    "reward": lambda i: i,
    "discount": lambda i: (i % 3 != 0) * 1.0,
    "end": lambda i: (i % 5 == 4) * 1.0,
    "next_obs": lambda i: i + 1,
    "behaviour_log_prob": lambda i: -0.5 * i,
}


def test_first_coordinates_describe_the_transitions():
    for i in range(12):
        for f in FIELDS:
            assert np.ravel(transition(i)[f])[0] == FIRST[f](i)


def filled(capacity, count):
    replay = SequenceReplay(capacity, OBS, ACT, SEQ)
    for i in range(count):
        replay.add(**transition(i))
    return replay


def check_batch(batch, count, capacity, k, b):
    """Shapes, field consistency, consecutive insertion indices, all within the stored window."""
    shapes = {"obs": (OBS,), "next_obs": (OBS,), "action": (ACT,)}
    assert set(batch) == set(FIELDS)
    for f in FIELDS:
        assert batch[f].shape == (k, SEQ, b) + shapes.get(f, ()), f
        assert batch[f].dtype == np.float32
    index = batch["reward"]  # [K, T, B]
    for f in FIELDS:  # every field of a slot comes from the same transition
        first = batch[f].reshape(k, SEQ, b, -1)[..., 0]
        np.testing.assert_array_equal(first, np.float32(FIRST[f](index)), err_msg=f)
    np.testing.assert_array_equal(batch["obs"][..., 1] - batch["obs"][..., 0], 0.25)
    # T consecutive transitions in insertion order ...
    np.testing.assert_array_equal(np.diff(index, axis=1), 1.0)
    # ... all among the last `capacity` inserted: never the newest next to the oldest.
    oldest = max(0, count - capacity)
    assert index.min() >= oldest and index.max() <= count - 1
    return index


@pytest.mark.parametrize("count", [4, 9, 13])
def test_sequences_before_the_buffer_wraps(count):
    capacity = 13
    replay = filled(capacity, count)
    assert replay.can_sample() == (count >= SEQ)
    index = check_batch(replay.sample(np.random.default_rng(count), 5, 3), count, capacity, 3, 5)
    starts = index[:, 0, :]
    assert starts.min() >= 0 and starts.max() <= count - SEQ


def test_cannot_sample_before_one_sequence_is_stored():
    replay = filled(13, SEQ - 1)
    assert not replay.can_sample()
    replay.add(**transition(SEQ - 1))
    assert replay.can_sample()


@pytest.mark.parametrize("count", [14, 20, 26, 27, 40])
def test_sequences_after_the_buffer_wraps(count):
    capacity = 13
    replay = filled(capacity, count)
    assert replay.size == capacity and replay.cursor == count % capacity
    rng = np.random.default_rng(count)
    seen = set()
    for _ in range(20):
        index = check_batch(replay.sample(rng, 8, 4), count, capacity, 4, 8)
        seen |= set(index[:, 0, :].astype(int).ravel().tolist())
    # Every legal start is used, from the oldest stored transition to the last full sequence,
    # including the ones whose sequence runs over the physical end of the array.
    assert seen == set(range(count - capacity, count - SEQ + 1))


def test_sequences_wrapping_physically_are_contiguous_in_time():
    capacity, count = 13, 20  # cursor at 7: storage holds 13..19 in slots 0..6 and 7..12 in 7..12
    replay = filled(capacity, count)
    np.testing.assert_array_equal(replay.data["reward"], [13, 14, 15, 16, 17, 18, 19, 7, 8, 9, 10, 11, 12])
    index = check_batch(replay.sample(np.random.default_rng(1), 64, 4), count, capacity, 4, 64)
    start = index[:, 0, :]
    across = (start >= 10) & (start <= 12)  # start in slots 10..12 and continue in slots 0..
    assert np.any(across)


@pytest.mark.parametrize("count", [6, 13, 31])
def test_state_restore_round_trip(count):
    capacity = 13
    replay = filled(capacity, count)
    state = {k: (np.array(v) if isinstance(v, np.ndarray) else v) for k, v in replay.state().items()}
    assert state["size"] == min(count, capacity) and state["cursor"] == count % capacity
    for f in FIELDS:
        assert len(state[f]) == state["size"]
    fresh = SequenceReplay(capacity, OBS, ACT, SEQ)
    fresh.restore(state)
    assert (fresh.size, fresh.cursor) == (replay.size, replay.cursor)
    for f in FIELDS:
        np.testing.assert_array_equal(fresh.data[f][: fresh.size], replay.data[f][: replay.size])
    a, b = replay.sample(np.random.default_rng(5), 6, 2), fresh.sample(np.random.default_rng(5), 6, 2)
    for f in FIELDS:
        np.testing.assert_array_equal(a[f], b[f])
    # Both continue identically, through the wrap.
    for i in range(count, count + 17):
        replay.add(**transition(i))
        fresh.add(**transition(i))
    a, b = replay.sample(np.random.default_rng(6), 6, 2), fresh.sample(np.random.default_rng(6), 6, 2)
    for f in FIELDS:
        np.testing.assert_array_equal(a[f], b[f])
    check_batch(b, count + 17, capacity, 2, 6)
