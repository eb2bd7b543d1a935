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

import numpy as np
import pytest

from update_oracle import CASES, case_name, fingerprint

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
