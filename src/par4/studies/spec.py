"""Study specs: a grid, an ensemble (Monte Carlo) or a tuning campaign, as a TOML file or a dict.

A study is a pure function of its spec and seed.  A spec file looks like::

    [study]
    kind = "ensemble"                 # grid | ensemble | tune
    name = "nudged starts"
    seed = 1
    samples = 100                     # ensemble size (par4 study run --samples overrides)
    controllers = ["apd", "anpd", "nanpd"]   # every controller runs on the same samples (paired)
    metrics = ["rmse", "rmse_xz", "peak_torque", "saturated_fraction"]   # what the report shows
    chunk_size = 20                   # samples per task (default: 64-256, fewer where the workers need tasks)

    [scenario]                        # the base scenario: the tables of a scenario file
    file = "base.toml"                # optional, relative to the spec; the tables below override it
    [scenario.simulation]
    start = [-0.145, 0.0, -0.53]
    [scenario.controllers.anpd-literal]   # a labelled variant: its type and gain overrides
    controller = "anpd"
    preset = "paper-literal"

    [distributions."simulation.start[0]"]   # see par4.studies.distributions
    dist = "uniform"
    low = -1e-9
    high = 1e-9
    mode = "offset"

    [grid]                            # kind = "grid": the Cartesian product (x samples, if any)
    "controller.kp" = [1e4, 2e4]

    [tune]                            # kind = "tune": see par4.studies.tune
    sampler = "cmaes"

Scenario keys (grid axes, distributions, tuned gains) are those of
:func:`par4.studies.batch.apply_change` (``controller.<gain>``,
``robot.<field>``, ``trajectory.<field>``, ``simulation.<setting>``), plus
``mujoco.<option>``, ``controllers.<label>.<gain>`` (one controller of the
study only) and ``KEY[i]`` for one element of a vector (``simulation.start[1]``).
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import re
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from par4.errors import ConfigError, read_toml
from par4.simulation.scenario import parse_key
from par4.studies.batch import METRIC_COLUMNS, metric_columns
from par4.studies.distributions import parse_distribution

__all__ = [
    "degenerate_inputs",
    "StudySpec",
    "KINDS",
    "METRICS",
    "load_study",
    "parse_study",
    "get_value",
    "set_value",
    "build_scenario",
    "check_tune",
    "SAMPLERS",
    "AGGREGATES",
    "int_setting",
    "num_setting",
    "space_key",
    "planned_runs",
    "check_size",
]

#: Kinds of study.
KINDS = ("grid", "ensemble", "tune")
#: Metric columns of a study row of the default robot (vectors split per axis / motor): those of a batch row;
#: a study of another robot has ``rms_torque_1`` ... ``rms_torque_<n>`` (:meth:`StudySpec.n_motors`).
METRICS = METRIC_COLUMNS
DEFAULT_METRICS = ("rmse", "rmse_xz", "peak_torque", "saturated_fraction")

_STUDY_KEYS = {"kind", "name", "seed", "samples", "controllers", "metrics", "chunk_size", "bootstrap"}
_TOP = {"study", "scenario", "distributions", "grid", "tune"}
_SCENARIO_KEYS = {"file", "robot", "trajectory", "simulation", "controllers", "mujoco"}


@dataclass(frozen=True)
class StudySpec:
    """A checked study spec.

    Parameters
    ----------
    kind : str
        ``grid``, ``ensemble`` or ``tune``.
    name : str
        A label for reports.
    seed : int
        The study seed; every sample's draws come from it and the sample id.
    samples : int
        Ensemble size (per grid cell for a grid).  A tuning study does not
        read it: its sizes are ``tune.trials`` per controller, ``tune.ensemble``
        samples per trial and ``tune.evaluate`` samples in the final comparison.
    controllers : tuple of str
        Controller labels, each run on every sample (paired).
    metrics : tuple of str
        Metrics the report shows.
    chunk_size : int or None
        Samples per task; None picks one from the study size.
    bootstrap : int
        Bootstrap resamples of the report's intervals.
    scenario : dict
        The base scenario's tables (a scenario file's ``file`` already merged in).
    distributions : tuple of Distribution
    grid : dict
        Axis key -> list of values.
    tune : dict
        The ``[tune]`` table (see :mod:`par4.studies.tune`).
    """

    kind: str = "ensemble"
    name: str = "study"
    seed: int = 0
    samples: int = 1
    controllers: tuple = ("anpd",)
    metrics: tuple = DEFAULT_METRICS
    chunk_size: int | None = None
    bootstrap: int = 2000
    scenario: dict = field(default_factory=dict)
    distributions: tuple = ()
    grid: dict = field(default_factory=dict)
    tune: dict = field(default_factory=dict)

    # ---- identity ------------------------------------------------------

    def to_dict(self) -> dict:
        """The spec as plain data (what ``study.json`` stores, and what workers rebuild it from)."""
        study = {
            "kind": self.kind,
            "name": self.name,
            "seed": self.seed,
            "samples": self.samples,
            "controllers": list(self.controllers),
            "metrics": list(self.metrics),
            "bootstrap": self.bootstrap,
        }
        if self.chunk_size is not None:
            study["chunk_size"] = self.chunk_size
        d: dict[str, Any] = {"study": study, "scenario": copy.deepcopy(self.scenario)}
        if self.distributions:
            d["distributions"] = {x.key: {"dist": x.dist, "mode": x.mode, **x.params} for x in self.distributions}
        if self.grid:
            d["grid"] = copy.deepcopy(self.grid)
        if self.tune:
            d["tune"] = copy.deepcopy(self.tune)
        return d

    def to_json(self) -> str:
        """Canonical JSON of :meth:`to_dict` (sorted keys)."""
        return json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))

    def digest(self) -> str:
        """SHA-256 of the canonical JSON: two specs with the same digest give the same study."""
        return hashlib.sha256(self.to_json().encode()).hexdigest()

    def growth_digest(self) -> str:
        """The digest without the size of a grid or ensemble (two such specs share their samples)."""
        d = self.to_dict()
        if self.kind != "tune":
            d["study"].pop("samples")
        return hashlib.sha256(json.dumps(d, sort_keys=True, separators=(",", ":")).encode()).hexdigest()

    def with_samples(self, n: int | None) -> StudySpec:
        """The spec with another size (``--samples``): ensemble size, or trials per controller for tune."""
        if n is None:
            return self
        _check_samples(n)
        if self.kind == "tune":
            return replace(self, tune={**self.tune, "trials": n})
        _check_copies(self.kind, n, self.distributions, where="--samples")
        return replace(self, samples=n)

    # ---- scenarios -----------------------------------------------------

    def n_motors(self) -> int:
        """Motors of the base scenario's robot: a row's metric columns are ``metric_columns(n_motors)``."""
        return _motors(self.scenario)

    def user_code(self) -> dict:
        """{controller name: SHA-256 of its module's source} of the users' controllers (``module:Class``).

        Stored with the study: a resumed study whose controllers' code changed
        would mix rows of two laws (the spec names the class, not its code).
        """
        import inspect

        from par4.control import resolve_controller

        out: dict[str, str | None] = {}
        for label in self.controllers:
            name = self.controller_def(label)[0]
            if isinstance(name, str) and ":" in name and name not in out:
                cls = resolve_controller(name, where=f"controllers.{label}")
                try:
                    out[name] = hashlib.sha256(Path(inspect.getfile(cls)).read_bytes()).hexdigest()
                except (OSError, TypeError):  # no source file (defined interactively): nothing to compare
                    out[name] = None
        return out

    def controller_def(self, label: str) -> tuple[str, dict]:
        """(registered name, gain overrides) of a controller label."""
        table = dict(self.scenario.get("controllers", {}).get(label, {}))
        name = table.pop("controller", label)
        return name, table

    def base_scenario(self, label: str):
        """The base scenario with the controller of ``label``."""
        return _base_scenario(self.to_json(), label)

    def grid_cells(self) -> list[dict]:
        """The grid's cells (one empty cell when there is no grid), axes in file order."""
        if not self.grid:
            return [{}]
        import itertools

        keys = list(self.grid)
        return [dict(zip(keys, vals)) for vals in itertools.product(*(self.grid[k] for k in keys))]


_CACHE: dict = {}


def _base_scenario(spec_json: str, label: str):
    key = (spec_json, label)
    if key not in _CACHE:
        if len(_CACHE) > 64:
            _CACHE.clear()
        spec = parse_study(json.loads(spec_json))
        _CACHE[key] = build_scenario(spec.scenario, label)
    return _CACHE[key]


def build_scenario(tables: dict, label: str):
    """The base scenario of one controller of a study, from the spec's ``[scenario]`` tables and its label."""
    from par4.control import make_controller
    from par4.model.robot import Robot
    from par4.plants.mujoco import MujocoOptions
    from par4.simulation.scenario import Scenario, Settings
    from par4.trajectories import make_trajectory

    robot = Robot.from_dict(tables.get("robot", {}), "scenario.robot")
    traj = dict(tables.get("trajectory", {}))
    trajectory = make_trajectory(traj.pop("name", "sinusoid"), traj)
    sim = dict(tables.get("simulation", {}))
    known = {f.name for f in fields(Settings)}
    for k in sim:
        if k not in known:
            raise ConfigError(f"scenario.simulation.{k}: unknown key; accepted: {', '.join(sorted(known))}")
    if isinstance(sim.get("start"), list):  # anything else: Settings refuses it
        sim["start"] = tuple(sim["start"])
    settings = Settings(**sim)
    ctable = dict(tables.get("controllers", {}).get(label, {}))
    name = ctable.pop("controller", label)
    controller = make_controller(name, ctable, table=f"scenario.controllers.{label}" if name != label else None)
    mujoco = MujocoOptions.from_dict(tables.get("mujoco", {}), "scenario.mujoco")
    return Scenario(robot=robot, trajectory=trajectory, controller=controller, settings=settings, mujoco=mujoco)


# ---- keys ------------------------------------------------------------------

#: The forms of a scenario key, for messages.
_KEY_FORMS = (
    "controller.<gain>, controllers.<label>.<gain>, robot.<field>, trajectory.<field>, simulation.<setting>, "
    "mujoco.<option>, or KEY[i] for one element of a vector (simulation.start[0])"
)
_BRACKETS = re.compile(r"^(.*)\[([^\[\]]*)\]$")


def _check_element(where: str, base: str, v, idx: int, gain: bool) -> None:
    """Refuse element ``idx`` of ``base``'s value ``v`` where it has none (a ConfigError naming ``where``).

    A vector has ``len(v)`` elements; a single-number gain is per axis (x, y, z), 3 elements; any other
    single value takes no index.
    """
    if v is None:
        head = base.partition(".")[0]
        table = head if head in ("robot", "trajectory", "simulation", "mujoco") else "simulation"
        if head.startswith("controller"):
            table = "controllers.<label>"
        raise ConfigError(
            f"{where}: {base} is not set in the base scenario (None), so it has no element {idx}; "
            f"give it a value in [scenario.{table}], or use the key {base}"
        )
    if isinstance(v, (str, bytes, bool)) or (np.ndim(v) == 0 and not gain):
        raise ConfigError(f"{where}: {base} = {v!r} is a single value and takes no index; use the key {base}")
    n = 3 if np.ndim(v) == 0 else len(v)
    if idx >= n:
        raise ConfigError(
            f"{where}: index {idx} is out of range; {base} has {n} elements, {base}[0] to {base}[{n - 1}]"
        )


def _check_key(
    sc, key: str, label: str, controllers, where: str, what: str = "key", elements: bool = True, scenarios=None
) -> None:
    """Refuse a scenario key that names nothing in ``sc`` (the scenario of controller ``label``).

    Parameters
    ----------
    sc : Scenario
    key : str
        The key: ``controller.<gain>``, ``controllers.<label>.<gain>``, ``robot.<field>``, ...,
        ``KEY[i]`` (see :func:`get_value`).
    label : str
        The controller label ``sc`` was built for (``controllers.<label>.<gain>`` of another label
        is not checked against it).
    controllers : sequence of str
        The study's controller labels.
    where : str
        The input, for the message (``distributions.simulation.start[7]``).
    what : str
        What the key is, for the message (``distribution key``, ``grid key``).
    elements : bool
        Check that the value has the element ``KEY[i]`` names (off where another key sets the value).
    scenarios : dict, optional
        label -> scenario of every controller, to name those that have a gain ``sc``'s has not.
    """
    k = parse_key(key)
    base, idx = k.base, k.index
    if "[" in base or "]" in base:
        m = _BRACKETS.match(key)
        if m and "[" not in m.group(1) and "]" not in m.group(1):
            raise ConfigError(
                f"{where}: index {m.group(2)!r} of {m.group(1)}: expected a whole number >= 0 ({m.group(1)}[0])"
            )
        raise ConfigError(f"{where}: unknown {what} {key!r}; accepted: {_KEY_FORMS}")
    head, tail = k.table, k.name
    gain, one = False, k.label is not None
    if one:
        lab, g = k.label, k.name
        if not lab or not g or "." in g:
            raise ConfigError(f"{where}: unknown {what} {key!r}; one controller's gain is controllers.<label>.<gain>")
        if lab not in controllers:
            raise ConfigError(
                f"{where}: {lab!r} is not a label of study.controllers ({', '.join(controllers)}); "
                "controllers.<label>.<gain> sets a gain of one of them"
            )
        if lab != label:
            return
        head, tail = "controller", g
    if head == "controller" and tail:
        gains = [f.name for f in fields(sc.controller.gains)]
        if tail not in gains:
            name = sc.controller.name if sc.controller.name == label else f"{label} ({sc.controller.name})"
            have = [lab for lab, c in (scenarios or {}).items() if tail in {f.name for f in fields(c.controller.gains)}]
            has = "has" if len(have) == 1 else "have"
            hint = "" if one or not have else f"; {', '.join(have)} {has} it: controllers.{have[0]}.{tail} sets one's"
            raise ConfigError(f"{where}: unknown {what}; {name} has no gain {tail!r}; it has {', '.join(gains)}{hint}")
        v, gain = getattr(sc.controller.gains, tail), True
    elif head == "controller":
        v = sc.controller.name
    else:
        parts = {
            "robot": (sc.robot, "robot field", "field"),
            "trajectory": (sc.trajectory, f"field of trajectory {sc.trajectory.name}", "field"),
            "mujoco": (sc.mujoco, "MuJoCo option", "option"),
            "simulation": (sc.settings, "simulation setting", "setting"),
        }
        known_settings = [f.name for f in fields(sc.settings)]
        if (base not in known_settings) if k.bare else (head not in parts or not tail):
            raise ConfigError(f"{where}: unknown {what} {key!r}; accepted: {_KEY_FORMS}")  # not a key at all
        part, kind, placeholder = parts[str(head)]  # a table of parts, checked above
        known = [f.name for f in fields(part)]
        if tail not in known:
            raise ConfigError(
                f"{where}: unknown {what}; there is no {kind} {tail!r}; accepted: {head}.<{placeholder}> "
                f"with one of {', '.join(sorted(known))}"
            )
        v = getattr(part, tail)
    if idx is not None and elements:
        _check_element(where, base, v, idx, gain)


def get_value(sc, key: str, label: str | None = None):
    """The value of a scenario key (``KEY[i]`` gives one element); None where it has none.

    An element the value has not (an index past its end, an index of a single value) is a
    ConfigError naming the key.
    """
    k = parse_key(key)
    base, idx, head, tail = k.unlabelled, k.index, k.table, k.name
    if head == "controller" and tail:
        v = getattr(sc.controller.gains, tail, None)
    elif head == "controller":
        v = sc.controller.name
    elif head == "robot":
        v = getattr(sc.robot, tail, None)
    elif head == "trajectory":
        v = getattr(sc.trajectory, tail, None)
    elif head == "mujoco":
        v = getattr(sc.mujoco, tail, None)
    elif head == "simulation":
        v = getattr(sc.settings, tail, None)
    else:  # names nothing
        v = None
    if idx is not None and v is not None:
        _check_element(key, base, v, idx, gain=head == "controller" and bool(tail))
        v = v[idx] if np.ndim(v) else v  # a single-number gain is the same on every axis
    return v


def set_value(sc, key: str, value, label: str | None = None):
    """The scenario with a key set; ``controllers.<label>.<gain>`` applies to that label only.

    A key that names nothing, or an element its value has not, is a ConfigError naming the key.
    """
    from par4.studies.batch import apply_change

    k = parse_key(key)
    if "[" in k.base or "]" in k.base:
        raise ConfigError(f"{key}: unknown key; accepted: {_KEY_FORMS}")
    if k.label is not None and k.label != label:
        return sc
    base, idx, head, tail = k.unlabelled, k.index, k.table, k.name
    if idx is not None:
        cur = get_value(sc, base)
        _check_element(key, base, cur, idx, gain=head == "controller" and bool(tail))
        cur = list(np.broadcast_to(np.asarray(cur, dtype=float), (3,)) if np.ndim(cur) == 0 else cur)
        cur[idx] = value
        value = tuple(float(v) for v in cur)
    if head == "mujoco":
        known = {f.name for f in fields(sc.mujoco)}
        if tail not in known:
            raise ConfigError(f"{key}: unknown MuJoCo option; accepted: {', '.join(sorted(known))}")
        return replace(sc, mujoco=replace(sc.mujoco, **{tail: value}))
    return apply_change(sc, base, value, what="key")


# ---- parsing ---------------------------------------------------------------


def _merge(a: dict, b: dict) -> dict:
    out = copy.deepcopy(a)
    for k, v in b.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else copy.deepcopy(v)
    return out


def _int(where, v, lo=0):
    if isinstance(v, float) and v.is_integer():
        v = int(v)
    if isinstance(v, bool) or not isinstance(v, int) or v < lo:
        raise ConfigError(f"{where} = {v!r}: expected an integer >= {lo}")
    return v


def parse_study(data: dict, where: Path | None = None, *, samples: int | None = None) -> StudySpec:
    """Check a spec given as a dict (a parsed TOML file) and build its :class:`StudySpec`.

    Parameters
    ----------
    data : dict
        The spec's tables.
    where : Path, optional
        The spec file's folder, against which ``scenario.file`` is resolved.
    samples : int, optional
        Another size (``--samples``, see :meth:`StudySpec.with_samples`), given here so that the
        spec is checked with the size it runs with: a spec without distributions and
        ``samples = 100`` is accepted with ``samples=1``.
    """
    if not isinstance(data, dict):
        raise ConfigError(f"study spec = {data!r}: expected tables [study], [scenario], ...")
    for k in data:
        if k not in _TOP:
            raise ConfigError(f"{k}: unknown table of the study spec; accepted: {', '.join(sorted(_TOP))}")
    for k in ("study", "scenario", "grid", "tune"):  # a table each ([distributions]: below, with its form)
        if not isinstance(data.get(k, {}), dict):
            raise ConfigError(f"{k} = {data[k]!r}: expected a table [{k}]")
    st = dict(data.get("study", {}))
    for k in st:
        if k not in _STUDY_KEYS:
            raise ConfigError(f"study.{k}: unknown key; accepted: {', '.join(sorted(_STUDY_KEYS))}")
    kind = st.get("kind", "ensemble")
    if kind not in KINDS:
        raise ConfigError(f"study.kind = {kind!r}: choose one of {', '.join(KINDS)}")
    seed = _int("study.seed", st.get("seed", 0))
    own_samples = _int("study.samples", st.get("samples", 1 if kind == "grid" else 100), 1)
    if samples is not None:
        _check_samples(samples)
    copies_where = "--samples" if samples is not None else "study.samples" if "samples" in st else _DEFAULT_SAMPLES
    chunk = st.get("chunk_size")
    if chunk is not None:
        chunk = _int("study.chunk_size", chunk, 1)
    boot = _int("study.bootstrap", st.get("bootstrap", 2000), 100)
    metrics = st.get("metrics", list(DEFAULT_METRICS))
    if not isinstance(metrics, list) or not metrics:
        raise ConfigError(f"study.metrics = {metrics!r}: expected a non-empty list; accepted: {', '.join(METRICS)}")

    sc = dict(data.get("scenario", {}))
    for k in sc:
        if k not in _SCENARIO_KEYS:
            raise ConfigError(f"scenario.{k}: unknown key; accepted: {', '.join(sorted(_SCENARIO_KEYS))}")
    if "file" in sc:
        f = sc.pop("file")
        if not isinstance(f, str) or not f:
            raise ConfigError(
                f"scenario.file = {f!r}: expected the path of a scenario file, a string "
                '(file = "base.toml", relative to the spec)'
            )
        p = Path(f)
        if not p.is_absolute() and where is not None:
            p = where / p
        raw = _read_base_file(p)
        raw = {k: v for k, v in raw.items() if k in _SCENARIO_KEYS}
        sc = _merge(raw, sc)
    for k in ("trajectory", "simulation", "mujoco"):  # a table each (robot: Robot.from_dict says so)
        if not isinstance(sc.get(k, {}), dict):
            raise ConfigError(f"scenario.{k} = {sc[k]!r}: expected a table [scenario.{k}]")
    _check_metrics(metrics, "study.metrics:", sc)
    ctables = sc.get("controllers", {})
    if not isinstance(ctables, dict) or not all(isinstance(v, dict) for v in ctables.values()):
        raise ConfigError(f"scenario.controllers = {ctables!r}: expected tables [scenario.controllers.LABEL]")

    default_ctrl = ["apd", "anpd", "nanpd"] if kind != "grid" else ["anpd"]
    controllers = st.get("controllers", default_ctrl)
    if isinstance(controllers, str):
        controllers = [controllers]
    if not isinstance(controllers, list) or not controllers or not all(isinstance(c, str) for c in controllers):
        raise ConfigError(f"study.controllers = {controllers!r}: expected a non-empty list of controller names")
    if len(set(controllers)) != len(controllers):
        raise ConfigError(f"study.controllers = {controllers!r}: a label appears twice")
    for c in controllers:  # a label names files (best/LABEL.toml): no path separators, not hidden, not empty
        if not c.strip() or any(ch in c for ch in "/\\\0") or c.startswith("."):
            raise ConfigError(
                f"study.controllers: label {c!r} cannot name a file; use letters, digits, '_', '-', '.' or ':' "
                "(not '/', not a leading '.')"
            )

    dists = data.get("distributions", {})
    if not isinstance(dists, dict):
        raise ConfigError(f'distributions = {dists!r}: expected tables [distributions."KEY"]')
    dist_objs = tuple(parse_distribution(k, v) for k, v in dists.items())
    _check_copies(kind, own_samples if samples is None else samples, dist_objs, where=copies_where)

    grid = data.get("grid", {})
    if grid and kind != "grid":
        raise ConfigError(f"grid: only a study of kind 'grid' has one (study.kind = {kind!r})")
    for k, v in grid.items():
        if not isinstance(v, list) or not v:
            raise ConfigError(f"grid.{k} = {v!r}: expected a non-empty list of values")
        if k == "controller":
            raise ConfigError("grid.controller: list the controllers in study.controllers instead")
    tune = data.get("tune", {})
    if tune and kind != "tune":
        raise ConfigError(f"tune: only a study of kind 'tune' has one (study.kind = {kind!r})")
    spec = StudySpec(
        kind=kind,
        name=str(st.get("name", "study")),
        seed=seed,
        samples=own_samples,
        controllers=tuple(controllers),
        metrics=tuple(metrics),
        chunk_size=chunk,
        bootstrap=boot,
        scenario=sc,
        distributions=dist_objs,
        grid=dict(grid),
        tune=dict(tune),
    )
    if kind == "tune":
        spec = replace(spec, tune=check_tune(spec))
    _check_keys(spec)
    return spec.with_samples(samples)


_PER_MOTOR = re.compile(r"^rms_torque_\d+$")


def _motors(tables: dict) -> int:
    """Motors of the robot of a study's ``[scenario]`` tables."""
    from par4.model.robot import Robot

    return Robot.from_dict(tables.get("robot", {}), "scenario.robot").n


def _check_metrics(names, where: str, tables: dict) -> None:
    """Refuse a metric name that is no column of a row of the robot of ``tables`` (``where`` names the input)."""
    for m in names:
        if m in METRICS and not _PER_MOTOR.match(m):
            continue
        accepted = metric_columns(_motors(tables))
        if m not in accepted:
            raise ConfigError(f"{where} {m!r} is unknown; accepted: {', '.join(accepted)}")


def _read_base_file(path: Path) -> dict:
    """The tables of a study's base scenario file, checked as ``par4 simulate --config`` checks it."""
    from par4.simulation.scenario import parse_scenario

    raw = read_toml(path, "scenario")
    try:
        parse_scenario(raw)
    except ConfigError as exc:
        raise ConfigError(f"scenario.file {str(path)!r}: {exc}") from None
    return raw


#: Bytes the process that runs a study holds per planned run, at most: its unit in the plan, its row when the
#: rows are read back (a resume, ``load``, the report), its key in the set of stored runs.
BYTES_PER_RUN = 2048
#: Bytes the report holds per bootstrap resample (one statistic of each, 8 bytes, kept to take the quantiles).
BYTES_PER_RESAMPLE = 8


def planned_runs(spec: StudySpec) -> int:
    """Runs of a study: controllers x cells x samples; a tuning study's trials x ensemble + evaluation."""
    n = len(spec.controllers)
    if spec.kind == "tune":
        t = spec.tune
        return n * (int(t.get("trials", 40)) * int(t.get("ensemble", 4)) + int(t.get("evaluate", 0)))
    cells = 1
    for v in spec.grid.values():
        cells *= len(v)
    return n * cells * spec.samples


def check_size(spec: StudySpec) -> None:
    """Refuse a study too large to plan, store and report within the memory budget, with the estimate.

    The budget is ``[scenario.simulation] memory_budget`` where given (at most the machine's memory), else
    the default run budget (a fraction of the memory available).  Checked before anything is planned: a
    study of 1e12 samples is refused in microseconds rather than growing a plan of 1e12 units.
    """
    from par4.simulation.budget import check_explicit_budget, default_budget, format_bytes

    given = spec.scenario.get("simulation", {}).get("memory_budget")
    if isinstance(given, (int, float)) and not isinstance(given, bool):
        check_explicit_budget(float(given), "scenario.simulation.memory_budget")
        budget, what = float(given), f"scenario.simulation.memory_budget = {given!r}"
    else:
        budget, what = float(default_budget()), "the default budget (half the memory available)"
    runs = planned_runs(spec)
    need = float(runs) * BYTES_PER_RUN
    if need > budget:
        if spec.kind == "tune":
            t = spec.tune
            size = (
                f"tune.trials = {t.get('trials')}, tune.ensemble = {t.get('ensemble')}, "
                f"tune.evaluate = {t.get('evaluate')}"
            )
        else:
            size = f"study.samples = {spec.samples}" + (
                f" x {runs // (spec.samples * len(spec.controllers))} cells" if spec.grid else ""
            )
        raise ConfigError(
            f"{size}: {runs:.4g} runs of {len(spec.controllers)} controller(s); their plan and rows would take "
            f"about {format_bytes(need)} ({BYTES_PER_RUN} bytes a run), more than {what} ({format_bytes(budget)}); "
            "ask for fewer runs (a study grows later: --resume with more --samples)"
        )
    boot = float(spec.bootstrap) * BYTES_PER_RESAMPLE
    if boot > budget:
        raise ConfigError(
            f"study.bootstrap = {spec.bootstrap}: the report's resamples would take about {format_bytes(boot)}, "
            f"more than {what} ({format_bytes(budget)}); 2000 (the default) to 100000 resamples give stable intervals"
        )


def _check_samples(n) -> None:
    """Refuse a size (``--samples``) that is not an integer >= 1."""
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ConfigError(f"samples = {n!r}: expected an integer >= 1")


#: ``where`` of :func:`_check_copies` for a spec that gives no ``study.samples``.
_DEFAULT_SAMPLES = "default"


def _check_copies(kind: str, samples: int, distributions, where: str = "study.samples") -> None:
    """Refuse several samples of a grid or ensemble with nothing to sample: par4's runs are deterministic, so the
    samples would be copies of one run, and statistics over them would treat copies as independent draws.

    ``where`` is the input the number came from: ``study.samples``, ``--samples`` or
    :data:`_DEFAULT_SAMPLES` (the spec gives none)."""
    if kind != "tune" and samples > 1 and not distributions:
        what = (
            f"study.samples = {samples} (the default of a spec without it)"
            if where == _DEFAULT_SAMPLES
            else f"{where} = {samples}"
        )
        one = "--samples 1" if where == "--samples" else "samples = 1 in [study] or --samples 1"
        raise ConfigError(
            f"{what}: with no [distributions] every sample is the same run (the runs are "
            f"deterministic); give distributions to sample over (a start nudged by 1e-9 m, say), or {one}"
        )


def _plant_may_be_mujoco(spec: StudySpec) -> bool:
    """Whether a grid axis or a distribution over ``simulation.plant`` can make the plant ``mujoco``."""
    plant = ("simulation.plant", "plant")
    return any(k in plant and "mujoco" in v for k, v in spec.grid.items()) or any(
        d.key in plant and d.dist == "choice" and "mujoco" in d.params["values"] for d in spec.distributions
    )


def _check_keys(spec: StudySpec) -> None:
    """Build every controller's base scenario and apply each key once, so that bad keys fail before any run.

    First every key is looked up (an unknown key, or an element its value has not, is refused with
    the forms a key takes), then the MuJoCo options are checked against the plant, then each key is
    applied once.
    """
    # what sets a MuJoCo option: with another plant it would be silently ignored
    mujoco = [
        *(f"scenario.mujoco.{k} = {v!r}" for k, v in spec.scenario.get("mujoco", {}).items()),
        *(f"distributions.{d.key}" for d in spec.distributions if d.key.startswith("mujoco.")),
        *(f"grid.{k}" for k in spec.grid if k.startswith("mujoco.")),
        *(
            f"tune.space.{label}.{k}"
            for label, table in spec.tune.get("space", {}).items()
            for k in table
            if space_key(k).startswith("mujoco.")
        ),
    ]
    plant_varies = _plant_may_be_mujoco(spec)
    # each grid value must build a scenario in some cell (a value may be valid only with another key's:
    # distribution = "preload" with a preload): a value that fails in every cell it is in is refused here;
    # a combination that fails is a refused row of its own, with its inputs
    cells = spec.grid_cells()
    if len(cells) > _CHECKED_CELLS:  # a large grid: each value with the other keys at their first values
        cells = [{**cells[0], k: v} for k, vals in spec.grid.items() for v in vals]
    scenarios = {label: build_scenario(spec.scenario, label) for label in spec.controllers}
    for label, sc in scenarios.items():  # every key of every controller, before the plant and the values
        for d in spec.distributions:
            where = f"distributions.{d.key}"
            _check_key(sc, d.key, label, spec.controllers, where, "distribution key", scenarios=scenarios)
        for k in spec.grid:  # an element of a key another axis sets is checked in the cells
            own = parse_key(k).base not in spec.grid
            _check_key(sc, k, label, spec.controllers, f"grid.{k}", "grid key", elements=own, scenarios=scenarios)
    _check_one_setter(spec)
    if mujoco and any(sc.settings.plant != "mujoco" for sc in scenarios.values()) and not plant_varies:
        raise ConfigError(
            f'{mujoco[0]}: a MuJoCo option has no effect without plant = "mujoco" '
            '(set [scenario.simulation] plant = "mujoco")'
        )
    for label, sc in scenarios.items():
        for d in spec.distributions:
            if d.key.startswith("controllers.") and d.key.split(".")[1] != label:
                continue  # another controller's gain (as the runs draw it, for every controller)
            value = d.value(d.draw(np.random.default_rng(0)), get_value(sc, d.key, label))
            try:
                set_value(sc, d.key, value, label)
            except ConfigError as exc:
                raise ConfigError(f"distributions.{d.key}: {exc}") from None
            except (TypeError, ValueError) as exc:
                raise ConfigError(f"distributions.{d.key}: {type(exc).__name__}: {exc}") from None
        works: set = set()  # (key, value) pairs that build in some cell
        why: dict = {}  # (key, value) -> the first failure of a cell it is in
        for cell in cells:
            c, err = sc, None
            try:
                for k, v in cell.items():
                    c = set_value(c, k, tuple(v) if isinstance(v, list) else v, label)
            except ConfigError as exc:
                err = exc
            for kv in ((k, repr(v)) for k, v in cell.items()):
                if err is None:
                    works.add(kv)
                else:
                    why.setdefault(kv, err)
        for (k, v), err in why.items():
            if (k, v) not in works:
                raise ConfigError(f"grid.{k} = {v}: no cell it is in builds a scenario ({err})")


def _setters(spec: StudySpec) -> list[tuple[str, str]]:
    """(input, scenario key) of everything in a spec that sets a value per run: grid axes, distributions,
    search spaces."""
    out = [(f"grid.{k}", k) for k in spec.grid]
    out += [(f"distributions.{d.key}", d.key) for d in spec.distributions]
    for label, table in spec.tune.get("space", {}).items():
        for k in table:
            key = space_key(k)
            if key.startswith("controller."):  # a search space tunes its own controller's gain
                key = f"controllers.{label}.{key.partition('.')[2]}"
            out.append((f"tune.space.{label}.{k}", key))
    return out


def _targets(key: str, controllers) -> list[tuple[str, str, int | None]]:
    """What a (checked) key sets: (controller label, the value's canonical key, element or None for all)."""
    k = parse_key(key)
    if k.label is not None:
        return [(k.label, k.canonical, k.index)]
    return [(lab, k.canonical, k.index) for lab in controllers]  # a bare setting: duration is simulation.duration


def _check_one_setter(spec: StudySpec) -> None:
    """Refuse a value set by two inputs of the spec (a grid axis and a distribution, two draws, a draw and a
    search space): the run would take one of them, and the row would record the other.

    ``controller`` itself is chosen by ``study.controllers``: every sample runs each of them (paired), so
    nothing else may choose it.
    """
    seen: dict = {}
    for where, key in _setters(spec):
        if parse_key(key).base == "controller":
            raise ConfigError(
                f"{where}: the controller is not drawn or swept; list the controllers in study.controllers "
                "(every sample runs each of them, paired) and give variants their own labels in "
                "[scenario.controllers.LABEL]"
            )
        for lab, base, idx in _targets(key, spec.controllers):
            for (lab2, base2, idx2), where2 in seen.items():
                if lab2 == lab and base2 == base and (idx is None or idx2 is None or idx == idx2) and where2 != where:
                    what = base if idx is None and idx2 is None else f"{base}[{idx if idx is not None else idx2}]"
                    of = f" of controller {lab}" if base.startswith("controller.") else ""
                    raise ConfigError(
                        f"{where2} and {where}: both set {what}{of}; a value is set by one input of the spec "
                        "(one grid axis, one distribution or one search space): keep one of them"
                    )
            seen.setdefault((lab, base, idx), where)


#: Grids of up to this many cells have every cell checked when the spec is read (a cost per cell and
#: controller, each time a worker rebuilds the spec); larger ones have each value checked with the others'
#: first values.
_CHECKED_CELLS = 256


def load_study(path: str | Path, *, samples: int | None = None) -> StudySpec:
    """Read and check a study spec TOML file; ``samples`` as in :func:`parse_study`."""
    p = Path(path)
    return parse_study(read_toml(p, "study spec"), p.parent, samples=samples)


# ---- the [tune] table ----------------------------------------------------

#: optuna samplers.
SAMPLERS = ("cmaes", "tpe", "random")
#: How a trial's runs are aggregated.
AGGREGATES = ("mean", "median", "max", "quantile")

_TUNE_KEYS = {"sampler", "trials", "batch", "ensemble", "evaluate", "penalty", "objective", "constraints", "space"}
_CONSTRAINTS = {"status", "max_saturated_fraction", "max_peak_torque"}


def int_setting(where, v, lo):
    """An integer setting >= lo (a whole float is accepted), or ConfigError naming ``where``."""
    if isinstance(v, float) and v.is_integer():
        v = int(v)
    if isinstance(v, bool) or not isinstance(v, int) or v < lo:
        raise ConfigError(f"{where} = {v!r}: expected an integer >= {lo}")
    return v


def num_setting(where, v, *, positive=False):
    """A finite number (> 0 with ``positive``), or ConfigError naming ``where``."""
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or (positive and v <= 0):
        raise ConfigError(f"{where} = {v!r}: expected a finite number" + (" > 0" if positive else ""))
    return float(v)


def space_key(k: str) -> str:
    """A search-space key as a scenario key: a bare gain name means ``controller.<gain>``."""
    return k if "." in k else f"controller.{k}"


def check_tune(spec) -> dict:
    """Check a spec's ``[tune]`` table; returns it with every default filled in."""
    t = dict(spec.tune)
    for k in t:
        if k not in _TUNE_KEYS:
            raise ConfigError(f"tune.{k}: unknown key; accepted: {', '.join(sorted(_TUNE_KEYS))}")
    sampler = t.get("sampler", "cmaes")
    if sampler not in SAMPLERS:
        raise ConfigError(f"tune.sampler = {sampler!r}: choose one of {', '.join(SAMPLERS)}")
    trials = int_setting("tune.trials", t.get("trials", 40), 1)
    batch = int_setting("tune.batch", t.get("batch", min(8, trials)), 1)
    ensemble = int_setting("tune.ensemble", t.get("ensemble", 4), 1)
    evaluate = int_setting("tune.evaluate", t.get("evaluate", 0), 0)
    penalty = num_setting("tune.penalty", t.get("penalty", 1.0))
    obj = dict(t.get("objective", {}))
    for k in obj:
        if k not in {"metric", "weights", "aggregate", "quantile"}:
            raise ConfigError(f"tune.objective.{k}: unknown key; accepted: aggregate, metric, quantile, weights")
    if "metric" in obj and "weights" in obj:
        raise ConfigError("tune.objective: give metric or weights, not both")
    weights = obj.get("weights", {obj.get("metric", "rmse"): 1.0})
    if not isinstance(weights, dict) or not weights:
        raise ConfigError(f"tune.objective.weights = {weights!r}: expected a table metric = weight")
    for m, wv in weights.items():
        _check_metrics([m], "tune.objective: metric", spec.scenario)
        num_setting(f"tune.objective.weights.{m}", wv)
    agg = obj.get("aggregate", "mean")
    if agg not in AGGREGATES:
        raise ConfigError(f"tune.objective.aggregate = {agg!r}: choose one of {', '.join(AGGREGATES)}")
    q = num_setting("tune.objective.quantile", obj.get("quantile", 0.9))
    if not 0 <= q <= 1:
        raise ConfigError(f"tune.objective.quantile = {q!r}: expected a value in [0, 1]")
    cons = dict(t.get("constraints", {"status": "completed"}))
    for k in cons:
        if k not in _CONSTRAINTS:
            raise ConfigError(f"tune.constraints.{k}: unknown; accepted: {', '.join(sorted(_CONSTRAINTS))}")
    if cons.get("status", "completed") not in ("completed", "any"):
        raise ConfigError(f"tune.constraints.status = {cons['status']!r}: choose completed or any")
    cons.setdefault("status", "completed")
    for k in ("max_saturated_fraction", "max_peak_torque"):
        if k in cons:
            cons[k] = num_setting(f"tune.constraints.{k}", cons[k])
    space = t.get("space", {})
    if not isinstance(space, dict):
        raise ConfigError(f"tune.space = {space!r}: expected tables [tune.space.LABEL]")
    for label in spec.controllers:
        if label not in space or not space[label]:
            raise ConfigError(
                f"tune.space.{label}: missing; every controller of study.controllers needs a "
                "search space (gain = {low = ..., high = ..., log = true|false})"
            )
    norm_space: dict = {}
    for label, table in space.items():
        if label not in spec.controllers:
            raise ConfigError(
                f"tune.space.{label}: not a controller of study.controllers ({', '.join(spec.controllers)})"
            )
        sc = build_scenario(spec.scenario, label)
        norm_space[label] = {}
        for k, r in table.items():
            w = f"tune.space.{label}.{k}"
            if not isinstance(r, dict) or not {"low", "high"} <= set(r) or not set(r) <= {"low", "high", "log"}:
                raise ConfigError(f"{w} = {r!r}: expected {{low = ..., high = ..., log = true|false}}")
            lo, hi = num_setting(f"{w}.low", r["low"]), num_setting(f"{w}.high", r["high"])
            log = bool(r.get("log", False))
            if not hi > lo or (log and lo <= 0):
                raise ConfigError(
                    f"{w}: low = {lo!r}, high = {hi!r}: expected low < high" + (", low > 0" if log else "")
                )
            key = space_key(k)
            if key.startswith("controllers.") and key.split(".")[1] != label:
                raise ConfigError(
                    f"{w}: the search space of {label} tunes {label}'s gains; give that key in "
                    f"[tune.space.{key.split('.')[1]}] as its gain name"
                )
            _check_key(sc, key, label, spec.controllers, w, "search-space key")
            try:
                set_value(sc, space_key(k), lo, label)
                set_value(sc, space_key(k), hi, label)
            except (ValueError, TypeError) as exc:
                raise ConfigError(f"{w}: {exc}") from None
            norm_space[label][k] = {"low": lo, "high": hi, "log": log}
    return {
        "sampler": sampler,
        "trials": trials,
        "batch": batch,
        "ensemble": ensemble,
        "evaluate": evaluate,
        "penalty": penalty,
        "objective": {"weights": {k: float(v) for k, v in weights.items()}, "aggregate": agg, "quantile": q},
        "constraints": cons,
        "space": norm_space,
    }


# ---- scoring ---------------------------------------------------------------


def degenerate_inputs(spec: StudySpec) -> list[str]:
    """What in a spec varies nothing: a distribution that draws one value (std 0, low == high, one choice),
    or a relative draw of a value that is 0 in the base scenario (every run's value is 0 then).

    Each is a line for a warning: the study runs, its samples alike in that input.
    """
    out = []
    for d in spec.distributions:
        p, w = d.params, f"distributions.{d.key}"
        if (
            (d.dist == "normal" and float(p["std"]) == 0.0)
            or (d.dist in ("uniform", "loguniform", "integers") and p["low"] == p["high"])
            or (d.dist == "choice" and len({repr(v) for v in p["values"]}) == 1)
        ):
            out.append(f"{w}: draws one value, so every sample has it; a constant belongs in [scenario]")
        elif d.mode == "relative":
            for label in spec.controllers:
                base = get_value(build_scenario(spec.scenario, label), d.key, label)
                values = base if isinstance(base, (list, tuple)) else [base]
                if any(isinstance(v, (int, float)) and v == 0 for v in values):
                    out.append(
                        f"{w}: mode = relative of a base value of 0 ({d.key} = {base!r}): every draw is 0; "
                        "use mode = offset"
                    )
                    break
    return out
