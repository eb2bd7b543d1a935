"""The learner update's math against recorded values of the implementation it replaced.

tests/data/update_oracle.json holds, for every preset (and the mixtures under Eq. 8's credit), one
update's losses, KLs, multipliers and gradient fingerprints on fixed inputs, written by
tests/update_oracle.py with the package at the commit it names. A change meant only to make the
update faster must reproduce them to float32 rounding; a change of the math must rewrite the file
(from the new code) in the same commit and say why.
"""

from __future__ import annotations

import json
from pathlib import Path

import jax
import numpy as np
import optax
import pytest

from update_oracle import CASES, case_name, fingerprint, fixed_inputs, former_optimizers

RECORDED = json.loads((Path(__file__).parent / "data" / "update_oracle.json").read_text())["cases"]


def test_every_case_is_recorded():
    assert sorted(RECORDED) == sorted(case_name(n, o) for n, o in CASES)


@pytest.mark.parametrize("name,overrides", CASES, ids=[case_name(n, o) for n, o in CASES])
def test_update_reproduces_the_recorded_values(name, overrides):
    want, got = RECORDED[case_name(name, overrides)], fingerprint(name, overrides)
    assert sorted(got) == sorted(want)  # the same KL and multiplier groups, the same gradient leaves
    for key, value in want.items():
        if key.startswith("grad/"):  # [sum, norm, dot with a fixed direction]: errors scale with the norm
            scale = abs(np.asarray(value)) + value[1]
            np.testing.assert_array_less(abs(np.asarray(got[key]) - value), 1e-4 * scale + 1e-7, err_msg=key)
        else:
            np.testing.assert_allclose(got[key], value, rtol=1e-5, atol=1e-7, err_msg=key)


@pytest.mark.parametrize("name", ["hmp-nkcd", "mpo"])
def test_the_optimisers_step_as_their_flattened_form_did(name):
    """Each Adam on the parameter tree moves every parameter as optax.flatten's one-vector Adam did
    (the form the learner used before), over three steps of the update's own gradients."""
    learner, state, policy, batch = fixed_inputs(name, ())
    grads = jax.jit(jax.grad(lambda t: learner._loss(t, state, batch, jax.random.PRNGKey(1))[0]))(
        (policy, state.critic, state.duals)
    )
    ours = (learner._policy_optimizer(policy), learner._critic_optimizer(), learner._dual_optimizer())
    for params, grad, new, former in zip(
        (policy, state.critic, state.duals), grads, ours, former_optimizers(learner.config, policy)
    ):
        a, b = params, params
        state_new, state_former = new.init(a), former.init(b)
        for step in range(3):
            g = jax.tree.map(lambda x, s=step: x * (1.0 + s), grad)  # the clip bites on later steps
            update_new, state_new = new.update(g, state_new, a)
            update_former, state_former = former.update(g, state_former, b)
            a, b = optax.apply_updates(a, update_new), optax.apply_updates(b, update_former)
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
            np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-9)
        assert any(np.any(np.asarray(x) != np.asarray(p)) for x, p in zip(jax.tree.leaves(a), jax.tree.leaves(params)))
