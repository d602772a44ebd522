import numpy as np
import pytest
from hypothesis import settings
from hypothesis import strategies as st

from par4 import compiling
from par4.model.robot import Robot

# The suite's process is par4's own, as the par4 command's is: it opts into numba's compile-time fixes
# (a library user's process gets none; tests/test_side_effects.py checks that in fresh interpreters).
compiling.install()

settings.register_profile("ci", max_examples=60, deadline=None, derandomize=True)
settings.load_profile("ci")


@pytest.fixture(scope="session")
def robot():
    return Robot()


def poses():
    """Plate positions in (a little beyond) the nominal workspace."""
    return st.tuples(
        st.floats(-0.32, 0.32), st.floats(-0.32, 0.32), st.floats(-0.68, -0.5)
    ).map(np.array).filter(lambda X: np.hypot(X[0], X[1]) <= 0.32)


def velocities(scale=3.0):
    return st.tuples(*[st.floats(-scale, scale)] * 3).map(np.array)


def random_states(n, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        r = 0.3 * np.sqrt(rng.uniform())
        th = rng.uniform(0, 2 * np.pi)
        X = np.array([r * np.cos(th), r * np.sin(th), rng.uniform(-0.65, -0.5)])
        out.append((X, rng.normal(scale=2.0, size=3), rng.normal(scale=30.0, size=4)))
    return out
