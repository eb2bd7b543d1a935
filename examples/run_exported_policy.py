"""Run a policy written by `hmp export` with jax and numpy alone: hmp need not be installed.

    python examples/run_exported_policy.py policy.jaxexport [observations.npy [actions.npy]]

Checks the file against the SHA-256 in policy.jaxexport.json, then maps observations [B, O]
(float32; default one zero observation) to actions [B, D] in [-1, 1] and prints them (or saves
them to actions.npy). Rescale the actions to your robot's or simulator's bounds.
"""
import hashlib
import json
import sys

import numpy as np
from jax import export

path = sys.argv[1]
data = open(path, "rb").read()
meta = json.load(open(path + ".json"))
if hashlib.sha256(data).hexdigest() != meta["sha256"]:
    sys.exit(f"{path} does not match the checksum in {path}.json")
policy = export.deserialize(bytearray(data))
obs = np.load(sys.argv[2]) if len(sys.argv) > 2 else np.zeros((1, meta["obs_dim"]), np.float32)
actions = np.asarray(policy.call(obs.astype(np.float32)))
if len(sys.argv) > 3:
    np.save(sys.argv[3], actions)
else:
    print(actions)
