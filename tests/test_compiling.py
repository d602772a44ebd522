"""par4.compiling: numba's inliner made faster compiles the same code."""

import json
import os
import subprocess
import sys

import numba
import pytest

SCRIPT = r"""
import json, sys
import numpy as np
from par4 import compiling
from par4.model.dynamics import mass_matrix, coriolis_matrix
from par4.model.kinematics import joint_jacobians, inverse_kinematics
from par4.model.robot import Robot
r = Robot()
out = {"installed": list(compiling.installed())}
rng = np.random.default_rng(3)
vals = []
for _ in range(20):
    X = np.r_[rng.uniform(-0.2, 0.2, 2), rng.uniform(-0.6, -0.45)]
    V = rng.normal(0, 1, 3)
    for a in (inverse_kinematics(r, X), *joint_jacobians(r, X), mass_matrix(r, X), coriolis_matrix(r, X, V)):
        vals.extend(np.asarray(a, dtype=float).ravel().tolist())
out["values"] = [v.hex() for v in vals]
print(json.dumps(out))
"""


def _run(tmp_path, fixes: str) -> dict:
    env = {**os.environ, "PAR4_NUMBA_FIXES": fixes, "NUMBA_CACHE_DIR": str(tmp_path / f"cache{fixes}")}
    res = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, env=env, check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def test_the_fixed_inliner_compiles_the_same_numbers_as_numbas_own(tmp_path):
    fixed, plain = _run(tmp_path, "1"), _run(tmp_path, "0")
    assert plain["installed"] == []
    if numba.__version__.startswith("0.68."):
        assert fixed["installed"] == ["one_copy", "ir_cache"]  # the numba whose source par4 knows
    assert fixed["values"] == plain["values"]  # bit for bit, cold compilations in fresh processes


def test_install_is_idempotent():
    from par4 import compiling

    first = compiling.install()
    assert compiling.install() == first == compiling.installed()


@pytest.mark.parametrize("sites", [1, 3])
def test_a_function_inlined_at_several_sites_stays_correct(sites):
    from numba import njit

    @njit(inline="always")
    def leaf(x):
        s = 0.0
        for i in range(3):
            s += x * i if x > 0 else -x
        return s

    if sites == 1:

        @njit
        def caller(x):
            return leaf(x)

        expect = caller.py_func(2.5)
    else:

        @njit
        def caller(x):
            return leaf(x) + 2.0 * leaf(x - 5.0) - leaf(x + 1.0)

        expect = caller.py_func(2.5)
    assert caller(2.5) == expect
