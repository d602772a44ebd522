"""Gain tuning on optuna (CMA-ES, TPE or random search), robust and with the same budget per controller.

The ``[tune]`` table of a study spec::

    [tune]
    sampler = "cmaes"        # cmaes | tpe | random
    trials = 40              # evaluation budget per controller (par4 study run --samples overrides)
    batch = 8                # trials asked together and evaluated in parallel (part of the result)
    ensemble = 4             # samples of [distributions] each trial is scored on (the same for all)
    evaluate = 100           # then: every tuned controller on this many fresh samples (paired), 0 = skip
    penalty = 1.0            # added to a run's score when it breaks a constraint

    [tune.objective]
    metric = "rmse"          # or weights = {rmse = 1.0, peak_torque = 1e-6}
    aggregate = "mean"       # mean | median | max | quantile
    quantile = 0.9           # for aggregate = "quantile"

    [tune.constraints]
    status = "completed"     # a run that stops early breaks it ("any" to accept)
    max_saturated_fraction = 0.5
    max_peak_torque = 90.0

    [tune.space.apd]         # per controller label: gain (or any scenario key) -> range
    kp = {low = 1e3, high = 1e6, log = true}
    kd = {low = 10.0, high = 1e4, log = true}

Each trial's score is the aggregate, over the ensemble, of each run's
metric (or weighted sum of metrics) plus ``penalty`` for each run that breaks
a constraint; every controller is scored on the same ensemble (common random
numbers) with the same number of trials.  Trials are asked ``batch`` at a
time, each ask from a sampler seeded by the study seed, the controller and
the trial number, and told in trial order once the batch is done: the
campaign is deterministic whatever the cluster, and an interrupted campaign
resumed from ``optuna.journal`` ends where an uninterrupted one does.

The best gains of each controller are written to ``best/<label>.toml``, a
scenario file that ``par4 simulate --config best/<label>.toml`` runs (it names
its controller); with ``evaluate`` > 0 the tuned controllers are then compared
as an ensemble (rows of phase ``evaluate``, which ``par4 study report`` shows).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from par4.io import dumps
from par4.studies.spec import (  # noqa: F401 - re-exported
    AGGREGATES,
    METRICS,
    SAMPLERS,
    build_scenario,
    check_tune,
    set_value,
)
from par4.studies.spec import space_key as _space_key

__all__ = ["check_tune", "run_tune", "SAMPLERS", "AGGREGATES", "trial_score", "best_trials"]

# the [tune] table is checked where the spec is parsed (par4.studies.spec); re-exported here


def _violates(row: dict, cons: dict) -> bool:
    if cons.get("status") == "completed" and row["status"] != "completed":
        return True
    if "max_saturated_fraction" in cons and not row["saturated_fraction"] <= cons["max_saturated_fraction"]:
        return True
    if "max_peak_torque" in cons and not row["peak_torque"] <= cons["max_peak_torque"] * (1 + 1e-9):
        return True
    return False


def trial_score(rows: list[dict], tune: dict) -> tuple[float, bool]:
    """(objective value, feasible) of one trial's runs."""
    w = tune["objective"]["weights"]
    vals, feasible = [], True
    for r in rows:
        s = sum(wt * float(r[m]) for m, wt in w.items())
        bad = _violates(r, tune["constraints"])
        feasible &= not bad
        vals.append((0.0 if not math.isfinite(s) else s) + (tune["penalty"] if bad else 0.0))
    v = np.asarray(vals)
    agg = tune["objective"]["aggregate"]
    if agg == "mean":
        out = float(v.mean())
    elif agg == "median":
        out = float(np.median(v))
    elif agg == "max":
        out = float(v.max())
    else:
        out = float(np.quantile(v, tune["objective"]["quantile"]))
    return out, bool(feasible)


# ---- the campaign ----------------------------------------------------------


def _seed(seed: int, label_index: int, trial: int) -> int:
    ss = np.random.SeedSequence(int(seed), spawn_key=(3, label_index, trial))
    return int(ss.generate_state(1)[0])


def _sampler(kind: str, seed: int):
    import optuna

    if kind == "cmaes":
        return optuna.samplers.CmaEsSampler(seed=seed, warn_independent_sampling=False)
    if kind == "tpe":
        return optuna.samplers.TPESampler(seed=seed, constant_liar=True)
    return optuna.samplers.RandomSampler(seed=seed)


def _params_to_gains(params: dict) -> dict:
    return {_space_key(k): v for k, v in params.items()}


def _units(tune, label, trial, gains, phase="tune"):
    return [(phase, 0, sid, label, trial, gains) for sid in range(tune["ensemble"])]


def best_trials(studies: dict) -> dict:
    """label -> (trial number, params, value, feasible): the best feasible trial, else the best one."""
    out = {}
    for label, st in studies.items():
        done = [t for t in st.get_trials(deepcopy=False) if t.state.name == "COMPLETE"]
        if not done:
            continue
        feas = [t for t in done if t.user_attrs.get("feasible")]
        pool = feas or done
        best = min(pool, key=lambda t: (t.value, t.number))
        out[label] = (best.number, dict(best.params), float(best.value), bool(best.user_attrs.get("feasible")))
    return out


def _write_best(spec, store, label, trial, params, value, feasible) -> Path:
    import tomli_w

    sc = spec.base_scenario(label)
    for k, v in _params_to_gains(params).items():
        sc = set_value(sc, k, v, label)
    ctrl = sc.controller.to_dict()
    name = ctrl.pop("name")
    tables = {k: v for k, v in spec.scenario.items() if k in ("robot", "trajectory", "simulation", "mujoco")}
    data = {
        **json.loads(json.dumps(tables)),
        "controller": {"name": name},  # par4 simulate --config FILE runs the tuned controller, not the default one
        "controllers": {name: ctrl},
        "compare": {"controllers": [name]},
    }
    path = store.dir / "best" / f"{label}.toml"
    path.parent.mkdir(exist_ok=True)
    head = (
        f"# par4 study {spec.name!r}: {label} ({name}) tuned with {spec.tune['sampler']}, "
        f"{spec.tune['trials']} trials on {spec.tune['ensemble']} samples;\n"
        f"# best trial {trial}: objective {value:.6g} ({'feasible' if feasible else 'INFEASIBLE'}); "
        f"tuned {', '.join(f'{k} = {v:.6g}' for k, v in params.items())}\n"
        + (
            ""
            if feasible
            else "# INFEASIBLE: no trial met the constraints; these are the gains of the lowest objective\n"
        )
        + f"# run it: par4 simulate --config {path.name}\n"
    )
    tmp = path.with_suffix(".tmp")
    tmp.write_text(head + tomli_w.dumps(data))
    tmp.replace(path)
    return path


def run_tune(
    spec,
    store,
    *,
    workers=None,
    scheduler=None,
    quiet=True,
    executor="dask",
    on_chunk=None,
    progress_stream=None,
    fork_workers=False,
) -> Path:
    """Run (or resume) a tuning study whose store is open; see the module's notes."""
    import optuna

    from par4.studies.progress import Progress
    from par4.studies.runner import StudyInterrupted, make_executor, run_chunks

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    tune = spec.tune
    storage = optuna.storages.JournalStorage(
        optuna.storages.journal.JournalFileBackend(str(store.dir / "optuna.journal"))  # type: ignore[attr-defined]
    )
    studies = {
        label: optuna.create_study(
            study_name=f"par4-{label}", storage=storage, direction="minimize", load_if_exists=True
        )
        for label in spec.controllers
    }
    n_ctrl, T, E = len(spec.controllers), tune["trials"], tune["ensemble"]
    total = n_ctrl * T * E + n_ctrl * tune["evaluate"]
    done_keys = store.done("tune")
    ev_done = _evaluate_done(store, spec) if tune["evaluate"] else set()
    already = len(done_keys) * E + len(ev_done) * n_ctrl
    # a resumed campaign's counts start from its stored runs' statuses, as a resumed ensemble's do
    stored = (store.status_counts("tune") + store.status_counts("evaluate")) if already else None
    progress = Progress(total, done=already, label=spec.name, quiet=quiet, stream=progress_stream, counts=stored)
    shared = not isinstance(executor, str)  # the caller's executor (see run_study): kept running
    ex = None if not shared else executor

    def executor_():
        nonlocal ex
        if ex is None:
            ex = make_executor(executor, workers=workers, scheduler=scheduler, fork=fork_workers)
        return ex

    try:
        while True:
            # one round: every controller's open trials (left RUNNING by an interruption) or a new batch
            round_trials = {}
            for li, label in enumerate(spec.controllers):
                st = studies[label]
                trials = st.get_trials(deepcopy=False)
                running = [t for t in trials if t.state.name == "RUNNING"]
                n = len(trials)
                if not running and n >= T:
                    continue
                # a new batch, or the rest of the batch an interruption cut short (batches start at multiples of batch)
                target = min(n + tune["batch"], T) if not running else min(-(-n // tune["batch"]) * tune["batch"], T)
                asked = [(t.number, dict(t.params)) for t in running]
                while n < target:
                    st.sampler = _sampler(tune["sampler"], _seed(spec.seed, li, n))
                    tr = st.ask()
                    for k, r in tune["space"][label].items():
                        tr.suggest_float(k, r["low"], r["high"], log=r["log"])
                    asked.append((tr.number, dict(tr.params)))
                    n += 1
                round_trials[label] = asked
            if not round_trials:
                break
            chunks = [
                (f"{label}-{num:05d}", _units(tune, label, num, _params_to_gains(params)))
                for label, lst in round_trials.items()
                for num, params in lst
            ]
            if any(k not in store.done("tune") for k, _ in chunks):
                run_chunks(executor_(), store, spec, "tune", chunks, progress, on_chunk)
            rows = store.read_phase("tune")
            for label, lst in round_trials.items():
                for num, _ in lst:
                    sub = rows[(rows["controller"] == label) & (rows["trial"] == num)].sort_values("sample_id")
                    value, feasible = trial_score(sub.to_dict("records"), tune)
                    _set_attr(storage, studies[label], num, "feasible", feasible)
                    studies[label].tell(num, value)
        best = best_trials(studies)
        for label, (num, params, value, feas) in best.items():
            _write_best(spec, store, label, num, params, value, feas)
        (store.dir / "best" / "best.json").write_text(
            dumps(
                {
                    label: {"trial": num, "params": params, "objective": value, "feasible": feas}
                    for label, (num, params, value, feas) in best.items()
                },
                indent=1,
            )
        )
        if tune["evaluate"]:
            ev_done = _evaluate_done(store, spec)
            if len(ev_done) < tune["evaluate"]:
                ev = executor_()
                ev_chunks = _evaluate_chunks(spec, {k: v[1] for k, v in best.items()}, ev_done, ev.workers)
                run_chunks(ev, store, spec, "evaluate", ev_chunks, progress, on_chunk)
    except KeyboardInterrupt:
        progress.close()
        if ex is not None:
            ex.close()
            ex = None
        stored = len(store.done("tune")) * E + len(_evaluate_done(store, spec)) * n_ctrl
        raise StudyInterrupted(stored, total, store.dir) from None
    finally:
        if ex is not None and not shared:
            ex.close()
    progress.close()
    return store.dir


def _set_attr(storage, study, number, key, value):
    trial_id = storage.get_trial_id_from_study_id_trial_number(study._study_id, number)
    storage.set_trial_user_attr(trial_id, key, value)


def _evaluate_done(store, spec) -> set[int]:
    """Sample ids of the evaluate phase whose rows are stored for every controller."""
    df = store.read_phase("evaluate")
    if not len(df):
        return set()
    n = df.groupby("sample_id").size()
    return {int(s) for s, k in n.items() if k >= len(spec.controllers)}


def _evaluate_chunks(spec, best_params: dict, done: set[int] | frozenset = frozenset(), workers=None) -> list:
    """The evaluate phase's chunks of the sample ids not ``done``; a chunk's key names its first sample id.

    Cut from the ids still missing (as :func:`par4.studies.runner.plan_chunks`
    does), so a study resumed under another chunk size neither redoes nor
    skips a sample.
    """
    from par4.studies.runner import default_chunk

    n = spec.tune["evaluate"]
    size = default_chunk(spec, n, workers)
    ids = [sid for sid in range(n) if sid not in done]
    out = []
    for k in range(0, len(ids), size):
        part = ids[k : k + size]
        units = [
            ("evaluate", 0, sid, label, -1, _params_to_gains(best_params.get(label, {})))
            for sid in part
            for label in spec.controllers
        ]
        out.append((f"{part[0]:06d}", units))
    return out
