"""hmp: Hyperparameter Mixture Policies (Seyde et al., CoRL 2021) in JAX.

A mixture of diverse heads with a learned selector, trained by MPO with decoupled KL
constraints and a Retrace critic. Entry points: ``hmp.train.train`` and the ``hmp`` command.
"""
__version__ = "0.1.0"
