"""hmp: Hyperparameter Mixture Policies (Seyde et al., CoRL 2021) in JAX.

A mixture of diverse heads with a learned selector, trained by MPO with decoupled KL
constraints and a Retrace critic. Entry points: the ``hmp`` command, ``hmp.train.train``,
``hmp.envs.register`` for your own environments and ``hmp.load_policy`` for a trained policy.
"""
__version__ = "0.1.0"


def __getattr__(name: str):
    if name == "load_policy":  # imported on first use: ``import hmp`` stays free of JAX
        from hmp.policy import load_policy
        return load_policy
    raise AttributeError(f"module 'hmp' has no attribute {name!r}")
