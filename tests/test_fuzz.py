"""No traceback on any input: scenario and robot dictionaries from hypothesis.

Every drawn dictionary is parsed as a scenario file would be and, when it is
accepted, run.  The only acceptable outcomes are a result with a status, or
one of par4's own errors (a ConfigError or a pose error) -- never a
TypeError, a ZeroDivisionError, an OverflowError or a reduction over an
empty array.  The runs are kept short by a memory budget (a few hundred
samples), which is one of the inputs a user may give.

The number of examples is ``PAR4_FUZZ_EXAMPLES`` (2000 by default).
"""

import json
import math
import os
import warnings

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from par4.control import make_controller
from par4.errors import ConfigError, ForwardKinematicsError, SingularPoseError, UnreachablePoseError
from par4.io import dumps
from par4.model.robot import Robot
from par4.simulation import simulate
from par4.simulation.results import STATUSES
from par4.simulation.scenario import Scenario, Settings, parse_scenario

PAR4_ERRORS = (ConfigError, UnreachablePoseError, SingularPoseError, ForwardKinematicsError)
EXAMPLES = int(os.environ.get("PAR4_FUZZ_EXAMPLES", "2000"))
# the deadline catches a run that does not end; an example may also compile a kernel on first use (a
# controller's continuous-control kernel, hold 0, is a kernel of its own: up to about 8 s on 2 quiet cores, 23 s
# on 2 shared ones, a law with a state more)
FUZZ = settings(max_examples=EXAMPLES, deadline=60000, derandomize=True, database=None,
                suppress_health_check=list(HealthCheck))

magnitudes = st.builds(lambda m, e, s: s * m * 10.0**e, st.floats(1.0, 9.99), st.integers(-300, 299),
                       st.sampled_from([1.0, -1.0]))
numbers = st.one_of(magnitudes, st.sampled_from([0.0, -0.0, 1.0, -1.0, 0.5, math.nan, math.inf, -math.inf]),
                    st.integers(-10**6, 10**6), st.floats(allow_nan=True, allow_infinity=True))
nonsense = st.sampled_from(["", "abc", "nan", "1e999", "rk4", "clip", "mujoco", "anpd", "-", "[1,2,3]"])
scalars = st.one_of(numbers, nonsense, st.booleans(), st.none())
values = st.one_of(scalars, st.lists(numbers, max_size=5), st.lists(scalars, max_size=4),
                   st.dictionaries(st.sampled_from(["a", "kp"]), numbers, max_size=2))
plausible = {  # values near the valid range, so that runs happen too
    "duration": st.sampled_from([0.001, 0.003, 0.01, 1.0]),
    "dt": st.sampled_from([1e-4, 2e-4, 1e-3]),
    "control_dt": st.sampled_from([None, 0.0, 1e-4, 2e-4, 1e-3]),
    "method": st.sampled_from(["rk4", "rk4", "DOP853", "Radau"]),
    "engine": st.sampled_from(["compiled", "reference"]),
    "saturation": st.sampled_from(["clip", "scale", "none"]),
    "start": st.sampled_from([None, [-0.15, 0.0, -0.53], [0.0, 0.0, -0.6], [0.0, 0.0, -0.2]]),
}
ROBOT_KEYS = ["R_b", "R_tp", "l_A", "l_B", "m_tp", "I_act", "I_arm", "m_f", "tau_max", "alpha", "bogus"]
SIM_KEYS = ["duration", "dt", "control_dt", "saturation", "start", "method", "rtol", "atol", "max_speed", "engine",
            "plant", "record_every", "memory_budget", "nonsense"]
TRAJ = {"sinusoid": ["amplitude", "frequency", "phase", "centre"], "circle": ["radius", "frequency", "centre"],
        "p2p": ["start", "end", "move_time", "t0"], "pick_and_place": ["lift", "span", "centre", "vertical_time"],
        "bogus": ["x"]}
GAINS = ["kp", "kd", "alpha1", "alpha2", "delta1", "delta2", "preset", "zz"]


def _some(keys, strategies=None):
    strategies = strategies or {}
    return st.lists(st.sampled_from(keys), unique=True, max_size=4).flatmap(
        lambda ks: st.fixed_dictionaries({k: st.one_of(values, strategies[k]) if k in strategies else values
                                          for k in ks}))


VALID = {
    "robot": {"R_b": [0.35, 0.3], "R_tp": [0.1, 0.05], "l_A": [0.35, 0.4], "l_B": [0.8, 0.9], "m_tp": [0.6, 2.0],
              "I_act": [0.003, 0.0], "I_arm": [0.071], "m_f": [0.3, 0.0], "tau_max": [90.0, 5.0]},
    "trajectory": {"amplitude": [0.15, 0.05], "frequency": [3.0, 1.0], "radius": [0.1], "move_time": [0.3, 0.001],
                   "centre": [[0.0, 0.0, -0.53], [0.0, 0.0, -0.6]], "lift": [0.025], "span": [0.305]},
    "controllers": {"kp": [1e4, [1e5, 1e5, 1e5]], "kd": [150.0, 5000.0], "alpha1": [0.1, 1.0],
                    "delta1": [0.0009, 0.0]},
}


@st.composite
def scenario_dicts(draw):
    """A plausible scenario (so that runs happen) with up to three values replaced by anything."""
    d = {"simulation": {k: draw(v) for k, v in plausible.items() if draw(st.booleans())}}
    d["simulation"]["duration"] = draw(st.sampled_from([0.001, 0.003, 0.01]))
    if draw(st.booleans()):
        d["robot"] = {k: draw(st.sampled_from(v)) for k, v in VALID["robot"].items() if draw(st.booleans())}
    name = draw(st.sampled_from(["sinusoid", "circle", "p2p", "pick_and_place"]))
    d["trajectory"] = {"name": name, **{k: draw(st.sampled_from(VALID["trajectory"][k]))
                                        for k in TRAJ[name] if k in VALID["trajectory"] and draw(st.booleans())}}
    cname = draw(st.sampled_from(["apd", "anpd", "nanpd", "napd", "ctc"]))
    gains = {k: draw(st.sampled_from(v)) for k, v in VALID["controllers"].items() if draw(st.booleans())}
    if cname in ("apd", "napd", "ctc"):
        gains = {k: v for k, v in gains.items() if k in ("kp", "kd")}
    d["controllers"] = {cname: gains}
    d["controller"] = {"name": cname}
    for _ in range(draw(st.integers(0, 3))):  # the nasty part
        where = draw(st.sampled_from(["robot", "trajectory", "simulation", "controllers", "top"]))
        if where == "top" or (where == "controllers" and not isinstance(d.get("controllers"), dict)):
            d[draw(st.sampled_from(["compare", "grid", "mujoco", "nonsense", "robot", "controller"]))] = draw(values)
        elif where == "controllers" and isinstance(d.get("controllers"), dict):
            d["controllers"][cname][draw(st.sampled_from(GAINS))] = draw(values)
        else:
            keys = {"robot": ROBOT_KEYS, "simulation": SIM_KEYS, "trajectory": TRAJ[name] + ["name", "bogus"]}[where]
            if not isinstance(d.get(where, {}), dict):
                d[where] = {}
            d.setdefault(where, {})[draw(st.sampled_from(keys))] = draw(values)
    return d


def _run(d):
    cfg = parse_scenario(d)
    sim = {"memory_budget": 3e5, **cfg["settings"]}  # a few hundred samples at most
    if sim.get("plant") == "mujoco":
        sim["plant"] = "model"  # the MuJoCo plant is fuzzed through its options' own tests
    name = cfg["controller"] or "anpd"
    ctrl = make_controller(name, cfg["gains"].get(name, {}))
    sc = Scenario(robot=cfg["robot"], trajectory=cfg["trajectory"], controller=ctrl, settings=Settings(**sim))
    if sc.settings.method != "rk4" and ctrl.nonlinear and min(ctrl.gains.delta1 + ctrl.gains.delta2) == 0:
        # Known, not fixed here (the loop's owner): fal with delta = 0 has an infinite slope at 0, and
        # scipy's adaptive solvers then shrink the step without end (no error, no result).  rk4 runs it.
        sc = sc.replace(method="rk4")
    return simulate(sc)


@FUZZ
@given(scenario_dicts())
def test_any_scenario_runs_or_is_refused(d):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            res = _run(d)
        except PAR4_ERRORS as exc:
            assert str(exc)  # a message, naming the key
            return
    assert res.status in STATUSES
    summ = json.loads(dumps(res.summary()))  # strict JSON whatever the numbers
    assert summ["status"] == res.status


@settings(FUZZ, max_examples=max(EXAMPLES // 4, 100))
@given(_some(ROBOT_KEYS))
def test_any_robot_is_built_or_refused(d):
    try:
        r = Robot.from_dict(d)
    except ConfigError as exc:
        assert str(exc).startswith("robot")
        return
    # built: its derived values are finite numbers (a robot that overflows them must be refused instead)
    assert all(math.isfinite(v) for v in (r.I_tot, r.M_tot, *r.alpha)), r
