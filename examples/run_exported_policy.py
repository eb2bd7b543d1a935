"""Run a policy written by `hmp export` with jax and numpy alone: hmp need not be installed.

    python examples/run_exported_policy.py policy.jaxexport [observations.npy [actions.npy]]

Checks the file against the SHA-256 in policy.jaxexport.json, then maps observations (float32;
one [O] or a batch [B, O]; default one zero observation) to actions ([D] or [B, D], in [-1, 1])
and prints them, or saves them to actions.npy. Rescale the actions to your robot's or
simulator's bounds. Anything wrong (a missing or damaged file, observations of another width)
is one line on stderr and exit status 2.
"""

import hashlib
import json
import sys

import numpy as np
from jax import export


def fail(message: str) -> None:
    """One line on stderr and exit status 2 (bad input, as hmp's own commands)."""
    print(f"run_exported_policy: error: {message}", file=sys.stderr)
    sys.exit(2)


def read_description(path: str) -> dict:
    """The .json that `hmp export` writes beside the policy: its checksum and shapes."""
    try:
        with open(path + ".json") as file:
            meta = json.load(file)
        return {"sha256": str(meta["sha256"]), "obs_dim": int(meta["obs_dim"]), "action_dim": int(meta["action_dim"])}
    except OSError as error:
        fail(f"cannot read {path}.json, the description hmp export writes beside the policy ({error.strerror})")
    except (ValueError, KeyError, TypeError) as error:
        fail(f"{path}.json is not the description of an exported policy ({type(error).__name__}: {error})")


def load(path: str, meta: dict):
    """The exported function, after checking its bytes against the description's SHA-256."""
    try:
        with open(path, "rb") as file:
            data = file.read()
    except OSError as error:
        fail(f"cannot read {path} ({error.strerror})")
    if hashlib.sha256(data).hexdigest() != meta["sha256"]:
        fail(f"{path} does not match the checksum in {path}.json (truncated, damaged or another export's)")
    try:
        return export.deserialize(bytearray(data))
    except Exception as error:  # noqa: BLE001 (the checksum matched: a file this jax cannot read)
        fail(f"{path} cannot be loaded by this jax ({type(error).__name__}: {error})")


def observations(argv: list[str], obs_dim: int) -> np.ndarray:
    """[O] or [B, O] float32: the file's observations, or one zero observation [1, O]."""
    if len(argv) <= 2:
        return np.zeros((1, obs_dim), np.float32)
    try:
        obs = np.load(argv[2])
    except (OSError, ValueError) as error:
        fail(f"cannot read {argv[2]} as a numpy .npy file ({error})")
    if obs.ndim not in (1, 2) or obs.shape[-1] != obs_dim or not np.issubdtype(obs.dtype, np.number):
        fail(f"{argv[2]} holds observations of shape {obs.shape}; the policy takes ({obs_dim},) or (B, {obs_dim})")
    return obs.astype(np.float32)


def main(argv: list[str]) -> None:
    if len(argv) < 2:
        fail("usage: run_exported_policy.py policy.jaxexport [observations.npy [actions.npy]]")
    path = argv[1]
    meta = read_description(path)
    policy = load(path, meta)
    obs = observations(argv, meta["obs_dim"])
    actions = np.asarray(policy.call(np.atleast_2d(obs)))  # the export takes a batch [B, O]
    actions = actions[0] if obs.ndim == 1 else actions  # one observation in, one action out
    if len(argv) > 3:
        np.save(argv[3], actions)
        print(f"wrote {argv[3]} (actions of shape {actions.shape})")
    else:
        print(actions)


if __name__ == "__main__":
    main(sys.argv)
