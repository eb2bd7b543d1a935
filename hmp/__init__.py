"""hmp: Hyperparameter Mixture Policies (Seyde et al., CoRL 2021) in JAX.

A mixture of diverse heads with a learned selector, trained by MPO with decoupled KL
constraints and a Retrace critic. Entry points: the ``hmp`` command, ``hmp.train`` (the same from
Python, hmp/training.py), ``hmp.envs.register`` for your own environments and ``hmp.load_policy``
for a trained policy.
"""

import os as _os

__version__ = "0.1.0"

# Two host (CPU) devices: the training loop runs the actor's small forward passes on the second
# while a learner call occupies the first (XLA runs one computation at a time per device; see
# learner.actor_lag). Read when JAX starts its backend, so it must be set before any JAX work;
# HMP_HOST_DEVICES=1 leaves XLA_FLAGS alone.
if _os.environ.get("HMP_HOST_DEVICES", "2") != "1" and "xla_force_host_platform_device_count" not in _os.environ.get(
    "XLA_FLAGS", ""
):
    _os.environ["XLA_FLAGS"] = (_os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2").strip()


def __getattr__(name: str):
    """``hmp.train`` and ``hmp.load_policy``, imported on first use: ``import hmp`` stays free of JAX."""
    if name == "train":
        from hmp import training

        return training.train
    if name == "load_policy":
        from hmp.policy import load_policy

        return load_policy
    raise AttributeError(f"module 'hmp' has no attribute {name!r}")
