"""Replay of transitions, sampled as fixed-length sequences for Retrace.

A flat ring buffer of transitions in insertion order; a sequence is T consecutive transitions.
Sequences may run past an episode end: the learner masks the steps after it (retrace.valid_mask),
so every stored transition can start a sequence, including the last ones of an episode.

Fields per transition: obs [O], action [D] (the action as sampled, the one its behaviour
log-density scores), reward, discount (0 at termination), end (episode ended here),
next_obs [O] (kept so that a truncation bootstraps from the true last state), behaviour_log_prob.
"""

from __future__ import annotations

import numpy as np

FIELDS = ("obs", "action", "reward", "discount", "end", "next_obs", "behaviour_log_prob")


class SequenceReplay:
    def __init__(self, capacity: int, obs_dim: int, action_dim: int, sequence_length: int):
        self.capacity, self.sequence_length = capacity, sequence_length
        shapes = {"obs": (obs_dim,), "next_obs": (obs_dim,), "action": (action_dim,)}
        self.data = {f: np.zeros((capacity,) + shapes.get(f, ()), np.float32) for f in FIELDS}
        self.size = 0  # transitions stored
        self.cursor = 0  # next write position

    def add(self, **transition) -> None:
        for f in FIELDS:
            self.data[f][self.cursor] = transition[f]
        self.cursor = (self.cursor + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def can_sample(self) -> bool:
        return self.size >= self.sequence_length

    def sample(self, rng: np.random.Generator, batch_size: int, num_batches: int) -> dict:
        """num_batches batches of sequences, time-major: {field: [K, T, B, ...]}."""
        oldest = (self.cursor - self.size) % self.capacity
        starts = rng.integers(0, self.size - self.sequence_length + 1, size=(num_batches, batch_size))
        index = (oldest + starts[:, None, :] + np.arange(self.sequence_length)[None, :, None]) % self.capacity
        return {f: self.data[f][index] for f in FIELDS}

    def state(self) -> dict:
        """Contents for a checkpoint (copies of the filled part)."""
        return {"size": self.size, "cursor": self.cursor, **{f: v[: self.size].copy() for f, v in self.data.items()}}

    def restore(self, state: dict) -> None:
        self.size, self.cursor = int(state["size"]), int(state["cursor"])
        for f in FIELDS:
            self.data[f][: self.size] = state[f]
