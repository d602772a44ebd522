"""Study specs: every bad input is one ConfigError line naming the input, the value and what is accepted.

Keys of distributions and grids (unknown keys, elements a value has not), MuJoCo options without the
MuJoCo plant, the number of samples of a spec with nothing to sample, and tables that are not tables.
"""

import copy
import tomllib
from dataclasses import fields
from pathlib import Path

import pytest
from hypothesis import assume, given
from hypothesis import strategies as st

from par4.cli import main
from par4.errors import ConfigError
from par4.simulation.scenario import Settings
from par4.studies.distributions import MODES
from par4.studies.spec import build_scenario, get_value, load_study, parse_study, set_value

EXAMPLES = Path(__file__).resolve().parents[1] / "examples" / "studies"
ENSEMBLE = tomllib.loads((EXAMPLES / "ensemble.toml").read_text())
NUDGE = {"dist": "uniform", "low": -1e-9, "high": 1e-9}


def ensemble(**distributions):
    """The shipped ensemble with these distributions instead of its own."""
    d = copy.deepcopy(ENSEMBLE)
    d["distributions"] = distributions
    return d


def nudged(key, mode="offset"):
    return ensemble(**{key: {**NUDGE, "mode": mode}})


def refusal(data, **kw) -> str:
    """The message of the ConfigError ``parse_study`` raises for ``data``."""
    with pytest.raises(ConfigError) as info:
        parse_study(data, **kw)
    return str(info.value)


def write_toml(path: Path, data: dict) -> Path:
    """A spec as a TOML file (the few forms these tests use: tables of numbers, strings and lists)."""

    def value(v):
        if isinstance(v, str):
            return '"' + v + '"'
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        return repr(v)

    lines: list[str] = []

    def table(name, t):
        plain = {k: v for k, v in t.items() if not isinstance(v, dict)}
        if plain or not t:
            lines.append(f"[{name}]")
            lines.extend(f'"{k}" = {value(v)}' for k, v in plain.items())
        for k, v in t.items():
            if isinstance(v, dict):
                table(f'{name}."{k}"', v)

    for name, t in data.items():
        table(name, t)
    path.write_text("\n".join(lines) + "\n")
    return path


def run_cli(capsys, *argv):
    """(return code, stderr) of ``par4 ARGV``."""
    rc = main([str(a) for a in argv])
    return rc, capsys.readouterr().err


def assert_one_error_line(rc, err, *words):
    assert rc == 2, err
    assert "Traceback" not in err, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("par4 study: error: "), err
    for w in words:
        assert w in lines[0], (w, err)


# ---- 1. elements a value has not --------------------------------------------------


@given(i=st.integers(3, 10**12), mode=st.sampled_from(MODES))
def test_an_element_past_the_end_of_the_start_is_refused_by_name(i, mode):
    msg = refusal(nudged(f"simulation.start[{i}]", mode))
    assert msg.startswith(f"distributions.simulation.start[{i}]: index {i} is out of range; ")
    assert "simulation.start has 3 elements, simulation.start[0] to simulation.start[2]" in msg


@given(i=st.integers(0, 2), mode=st.sampled_from(MODES))
def test_every_element_of_the_start_is_accepted(i, mode):
    spec = parse_study(nudged(f"simulation.start[{i}]", mode))
    assert [d.key for d in spec.distributions] == [f"simulation.start[{i}]"]


@given(
    key=st.sampled_from(["robot.alpha", "controller.kp", "controllers.anpd.delta1", "trajectory.centre"]),
    i=st.integers(0, 10**6),
)
def test_an_element_of_any_vector_is_checked_against_its_length(key, i):
    n = 4 if key == "robot.alpha" else 3
    data = nudged(f"{key}[{i}]", "relative" if key != "trajectory.centre" else "offset")
    if i < n:
        parse_study(data)
    else:
        msg = refusal(data)
        assert f"index {i} is out of range; {key} has {n} elements, {key}[0] to {key}[{n - 1}]" in msg


@given(
    key=st.sampled_from(["simulation.duration", "simulation.saturation", "robot.m_tp", "duration", "controller"]),
    i=st.integers(0, 10**6),
    mode=st.sampled_from(MODES),
)
def test_an_index_of_a_single_value_is_refused(key, i, mode):
    msg = refusal(nudged(f"{key}[{i}]", mode))
    assert msg.startswith(f"distributions.{key}[{i}]: {key} = ")
    assert msg.endswith(f"is a single value and takes no index; use the key {key}")


def test_an_element_of_a_value_the_base_scenario_leaves_unset_is_refused():
    data = nudged("simulation.start[0]", "absolute")
    del data["scenario"]["simulation"]["start"]
    msg = refusal(data)
    assert msg.startswith("distributions.simulation.start[0]: simulation.start is not set in the base scenario (None)")


def test_get_value_and_set_value_refuse_an_element_by_name():
    sc = build_scenario(ENSEMBLE["scenario"], "anpd")
    assert get_value(sc, "simulation.start[2]") == -0.53
    assert set_value(sc, "simulation.start[1]", 0.01).settings.start == (-0.145, 0.01, -0.53)
    cases = [
        ("simulation.start[7]", "simulation.start[7]: index 7 is out of range; simulation.start has 3 elements"),
        ("simulation.duration[0]", "simulation.duration[0]: simulation.duration = 1.0 is a single value"),
        ("controller.kp[3]", "controller.kp[3]: index 3 is out of range; controller.kp has 3 elements"),
    ]
    for key, words in cases:
        for call, args in ((get_value, (sc, key)), (set_value, (sc, key, 0.0))):
            with pytest.raises(ConfigError) as info:
                call(*args)
            assert str(info.value).startswith(words), str(info.value)


def test_a_grid_key_is_checked_as_a_distribution_key_is():
    grid = {
        "study": {"kind": "grid", "controllers": ["apd"]},
        "scenario": {"simulation": {"duration": 0.01, "start": [-0.145, 0.0, -0.53]}},
    }
    assert "grid.simulation.start[7]: index 7 is out of range; simulation.start has 3 elements" in refusal(
        {**grid, "grid": {"simulation.start[7]": [0.0]}}
    )
    assert refusal({**grid, "grid": {"simulation.duration[0]": [0.01]}}).startswith(
        "grid.simulation.duration[0]: simulation.duration = 0.01 is a single value and takes no index"
    )
    assert len(parse_study({**grid, "grid": {"simulation.start[1]": [0.0, 1e-3]}}).grid_cells()) == 2


# ---- 2. MuJoCo options without the MuJoCo plant ------------------------------------


def test_scenario_mujoco_options_without_the_mujoco_plant_are_refused():
    data = copy.deepcopy(ENSEMBLE)
    data["scenario"]["mujoco"] = {"delay": 2}
    assert refusal(data) == (
        'scenario.mujoco.delay = 2: a MuJoCo option has no effect without plant = "mujoco" '
        '(set [scenario.simulation] plant = "mujoco")'
    )
    # an unknown option is named as such first, whatever the plant
    data["scenario"]["mujoco"] = {"dealy": 2}
    assert refusal(data).startswith("scenario.mujoco.dealy: unknown MuJoCo option; accepted: coulomb, delay")
    # with the MuJoCo plant, or a plant drawn from a choice that includes it, the option is accepted
    data["scenario"]["mujoco"] = {"delay": 2}
    data["scenario"]["simulation"]["plant"] = "mujoco"
    assert parse_study(data).scenario["mujoco"] == {"delay": 2}
    del data["scenario"]["simulation"]["plant"]
    data["distributions"]["simulation.plant"] = {"dist": "choice", "values": ["model", "mujoco"]}
    parse_study(data)
    data["distributions"]["simulation.plant"] = {"dist": "choice", "values": ["model"]}
    assert refusal(data).startswith("scenario.mujoco.delay = 2: a MuJoCo option has no effect")
    # an empty table sets nothing
    parse_study({**ENSEMBLE, "scenario": {**ENSEMBLE["scenario"], "mujoco": {}}})


def test_a_grid_over_the_plant_accepts_mujoco_options_only_where_it_includes_mujoco():
    grid = {
        "study": {"kind": "grid", "controllers": ["apd"]},
        "scenario": {"simulation": {"duration": 0.01}, "mujoco": {"delay": 2}},
    }
    for axis in ("simulation.plant", "plant"):
        assert len(parse_study({**grid, "grid": {axis: ["model", "mujoco"]}}).grid_cells()) == 2
        assert refusal({**grid, "grid": {axis: ["model"]}}).startswith("scenario.mujoco.delay = 2: a MuJoCo option")
    plain = {**grid, "scenario": {"simulation": {"duration": 0.01}}}
    assert refusal({**plain, "grid": {"simulation.plant": ["model"], "mujoco.delay": [0, 2]}}).startswith(
        'grid.mujoco.delay: a MuJoCo option has no effect without plant = "mujoco"'
    )


def test_the_cli_refuses_scenario_mujoco_options_without_the_mujoco_plant(tmp_path, capsys):
    data = copy.deepcopy(ENSEMBLE)
    data["scenario"]["mujoco"] = {"delay": 2}
    spec = write_toml(tmp_path / "mj.toml", data)
    rc, err = run_cli(capsys, "study", "run", spec, "--out", tmp_path / "out", "--quiet")
    assert_one_error_line(rc, err, "scenario.mujoco.delay = 2: a MuJoCo option has no effect without plant")
    assert not (tmp_path / "out" / "study.json").exists()


# ---- 3. the number of samples of a spec with nothing to sample ---------------------


def no_distributions(duration=0.01):
    d = copy.deepcopy(ENSEMBLE)
    del d["distributions"]
    d["scenario"]["simulation"]["duration"] = duration
    return d


def test_samples_given_to_the_parser_are_the_ones_checked(tmp_path):
    data = no_distributions()
    assert data["study"]["samples"] == 100
    assert refusal(data).startswith("study.samples = 100: with no [distributions] every sample is the same run")
    spec = parse_study(data, samples=1)
    one = parse_study({**data, "study": {**data["study"], "samples": 1}})
    assert spec.samples == 1 and spec.digest() == one.digest()
    assert load_study(write_toml(tmp_path / "nd.toml", data), samples=1).samples == 1
    assert parse_study({}, samples=1).samples == 1
    assert refusal(data, samples=5).startswith("--samples = 5: with no [distributions]")
    assert refusal(data, samples=0) == "samples = 0: expected an integer >= 1"
    # the size of a spec with distributions, and the trials of a tuning study, as with_samples gives them
    assert parse_study(ENSEMBLE, samples=7).samples == 7
    tune = tomllib.loads((EXAMPLES / "tune.toml").read_text())
    assert parse_study(tune, EXAMPLES, samples=3).tune["trials"] == 3


def test_the_default_number_of_samples_is_named_as_the_default():
    msg = refusal({})
    assert msg.startswith("study.samples = 100 (the default of a spec without it): with no [distributions]")
    assert msg.endswith("or samples = 1 in [study] or --samples 1")
    data = no_distributions()
    del data["study"]["samples"]
    assert refusal(data).startswith("study.samples = 100 (the default of a spec without it)")


def test_the_cli_names_the_default_samples_of_an_empty_spec(tmp_path, capsys):
    spec = tmp_path / "empty.toml"
    spec.write_text("")
    rc, err = run_cli(capsys, "study", "run", spec, "--out", tmp_path / "out", "--quiet")
    assert_one_error_line(rc, err, "study.samples = 100 (the default of a spec without it)", "--samples 1")


def test_samples_one_rescues_a_spec_without_distributions(tmp_path):
    from par4.studies import run_study

    data = no_distributions()
    data["study"]["controllers"] = ["apd"]
    spec = write_toml(tmp_path / "nd.toml", data)
    out = run_study(spec, tmp_path / "out", samples=1, executor="inline", quiet=True)
    assert (out / "study.json").exists()


# ---- 4. unknown keys, named first in every mode ------------------------------------

UNKNOWN = {
    "simulation.nonexistent": "unknown distribution key; there is no simulation setting 'nonexistent'; "
    "accepted: simulation.<setting> with one of atol, control_dt",
    "robot.nonexistent": "unknown distribution key; there is no robot field 'nonexistent'; "
    "accepted: robot.<field> with one of I_act",
    "trajectory.nonexistent": "unknown distribution key; there is no field of trajectory sinusoid 'nonexistent'",
    "mujoco.nonexistent": "unknown distribution key; there is no MuJoCo option 'nonexistent'",
    "controller.kx": "unknown distribution key; apd has no gain 'kx'; it has kp, kd",
    "controllers.anpd.kx": "unknown distribution key; anpd has no gain 'kx'; it has kp, kd, alpha1",
    "controllers.nope.kp": "'nope' is not a label of study.controllers (apd, anpd, nanpd)",
    "nonexistent": "unknown distribution key 'nonexistent'; accepted: controller.<gain>, controllers.<label>.<gain>",
    "simulation.start[-1]": "index '-1' of simulation.start: expected a whole number >= 0 (simulation.start[0])",
    "simulation.start[x]": "index 'x' of simulation.start: expected a whole number >= 0",
    "simulation.start[0][1]": "unknown distribution key 'simulation.start[0][1]'; accepted: controller.<gain>",
}


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("key", list(UNKNOWN))
def test_an_unknown_key_is_named_first_as_a_distribution_key(key, mode):
    msg = refusal(nudged(key, mode))
    assert msg.startswith(f"distributions.{key}: {UNKNOWN[key]}"), msg
    assert "grid key" not in msg and "no value there" not in msg


@given(name=st.text("abcdefghijklmnopqrstuvwxyz_", min_size=1, max_size=12), mode=st.sampled_from(MODES))
def test_any_unknown_setting_is_named_as_a_distribution_key(name, mode):
    known = {f.name for f in fields(Settings)}
    key = f"simulation.{name}"
    assume(name not in known)
    msg = refusal(nudged(key, mode))
    assert msg.startswith(f"distributions.{key}: unknown distribution key; there is no simulation setting {name!r}")


@given(
    index=st.one_of(st.integers(max_value=-1).map(str), st.text(min_size=1, max_size=5)), mode=st.sampled_from(MODES)
)
def test_any_index_but_a_whole_number_is_refused(index, mode):
    assume(not index.isdigit() and "[" not in index and "]" not in index)
    key = f"simulation.start[{index}]"
    msg = refusal(nudged(key, mode))
    assert msg.startswith(f"distributions.{key}: index {index!r} of simulation.start: expected a whole number >= 0")


def test_a_gain_of_one_controller_is_checked_against_that_controller_only():
    # apd has no alpha1: a distribution on anpd's alone is accepted, on every controller's refused
    parse_study(nudged("controllers.anpd.alpha1", "relative"))
    msg = refusal(nudged("controller.alpha1", "relative"))
    assert msg == (
        "distributions.controller.alpha1: unknown distribution key; apd has no gain 'alpha1'; it has kp, kd; "
        "anpd, nanpd have it: controllers.anpd.alpha1 sets one's"
    )


def test_an_unknown_grid_key_is_named_as_a_grid_key():
    grid = {"study": {"kind": "grid", "controllers": ["apd"]}, "scenario": {"simulation": {"duration": 0.01}}}
    msg = refusal({**grid, "grid": {"simulation.nonexistent": [1.0]}})
    assert msg.startswith("grid.simulation.nonexistent: unknown grid key; there is no simulation setting 'nonexistent'")


def test_an_unknown_search_space_key_is_named_as_such():
    tune = tomllib.loads((EXAMPLES / "tune.toml").read_text())
    label = tune["study"]["controllers"][0]
    tune["tune"]["space"][label]["kx"] = {"low": 1.0, "high": 2.0}
    msg = refusal(tune, where=EXAMPLES)
    assert msg.startswith(f"tune.space.{label}.kx: unknown search-space key; ")
    assert "grid key" not in msg


@pytest.mark.parametrize(
    ("key", "words"),
    [
        ("simulation.start[7]", "distributions.simulation.start[7]: index 7 is out of range"),
        ("simulation.duration[0]", "distributions.simulation.duration[0]: simulation.duration = 1.0 is a single value"),
        ("simulation.nonexistent", "distributions.simulation.nonexistent: unknown distribution key"),
        ("controller.kx", "distributions.controller.kx: unknown distribution key; apd has no gain 'kx'"),
    ],
)
def test_the_cli_prints_one_error_line_for_a_bad_key(tmp_path, capsys, key, words):
    spec = write_toml(tmp_path / "bad.toml", nudged(key))
    rc, err = run_cli(capsys, "study", "run", spec, "--out", tmp_path / "out", "--quiet")
    assert_one_error_line(rc, err, words)


# ---- tables that are not tables --------------------------------------------------


@pytest.mark.parametrize(
    ("data", "words"),
    [
        ({"study": 3}, "study = 3: expected a table [study]"),
        ({"grid": [1]}, "grid = [1]: expected a table [grid]"),
        ({"scenario": {"simulation": 3}}, "scenario.simulation = 3: expected a table [scenario.simulation]"),
        ({"scenario": {"mujoco": 3}}, "scenario.mujoco = 3: expected a table [scenario.mujoco]"),
        ({"scenario": {"trajectory": "x"}}, "scenario.trajectory = 'x': expected a table [scenario.trajectory]"),
        ({"scenario": {"simulation": {"start": 3}}}, "simulation.start = 3: expected 3 finite numbers"),
    ],
)
def test_a_table_that_is_not_a_table_is_refused(data, words):
    assert refusal({"study": {"samples": 1}, **data}).startswith(words)


@pytest.mark.parametrize("label", ["a/b", "../apd", ".hidden", " "])
def test_a_controller_label_that_cannot_name_a_file_is_refused(label):
    d = ensemble(**{"simulation.start[0]": NUDGE})
    d["study"]["controllers"] = ["apd", label]
    assert f"label {label!r} cannot name a file" in refusal(d)


@pytest.mark.parametrize(
    ("dist", "words"),
    [
        ({"dist": "uniform", "low": 0.001, "high": 0.001, "mode": "offset"}, "draws one value"),
        ({"dist": "normal", "mean": 0.0, "std": 0.0, "mode": "offset"}, "draws one value"),
        ({"dist": "choice", "values": [0.001, 0.001], "mode": "offset"}, "draws one value"),
        ({"dist": "uniform", "low": -0.1, "high": 0.1, "mode": "relative"}, "relative of a base value of 0"),
    ],
)
def test_a_study_whose_draws_vary_nothing_is_said(dist, words):
    from par4.studies.spec import degenerate_inputs

    spec = parse_study(ensemble(**{"simulation.start[1]": dist}))  # the shipped start's y is 0
    assert any(words in line and "simulation.start[1]" in line for line in degenerate_inputs(spec))
    assert degenerate_inputs(parse_study(ensemble(**{"simulation.start[1]": NUDGE}))) == []
