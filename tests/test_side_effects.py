"""Importing par4 and running it leave the process as they found it; the par4 command's opt-ins undo cleanly.

Each check runs in a fresh interpreter (``python -c``), since the test
suite itself opts into the compile fixes (``conftest.py``).
"""

import json
import os
import subprocess
import sys

import pytest

# A fingerprint of everything par4 could change in a process: the environment, numba's internals that the
# compile fixes replace, numba's option table and compile-event listeners, the collector, the finders.
_SNAPSHOT = r"""
import gc, os, sys
def snapshot():
    from numba.core import analysis, codegen, event, ir, targetconfig
    from numba.core import inline_closurecall as icc
    from numba.core.cpu import CPUTargetOptions
    import numba.np.linalg as linalg
    live = sorted(n for n, m in sys.modules.items() if n.startswith("numba.")
                  and getattr(m, "compute_live_map", analysis.compute_live_map) is not analysis.compute_live_map)
    return {
        "environ": dict(os.environ),
        "inline_ir": id(icc.InlineWorker.inline_ir),
        "inline_function": id(icc.InlineWorker.inline_function),
        "values": id(targetconfig.TargetConfig.values),
        "hash": id(targetconfig.TargetConfig.__hash__),
        "eq": id(targetconfig.TargetConfig.__eq__),
        "live_map": id(analysis.compute_live_map),
        "live_map_elsewhere": live,
        "rec_list_vars": id(ir.Inst._rec_list_vars),
        "optimize_functions": id(codegen.CPUCodeLibrary._optimize_functions),
        "ensure_blas": id(linalg.ensure_blas),
        "target_options": sorted(k for k in vars(CPUTargetOptions)),
        "listeners": sum(len(v) for v in event._registered.values()),
        "gc": gc.get_threshold(),
        "meta_path": [type(f).__name__ for f in sys.meta_path],
    }
"""


def _run(body: str) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    p = subprocess.run([sys.executable, "-c", _SNAPSHOT + body], capture_output=True, text=True, env=env, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    return json.loads(p.stdout.strip().splitlines()[-1])


def _differences(a: dict, b: dict) -> dict:
    return {k: (a[k], b.get(k)) for k in a if a[k] != b.get(k)}


@pytest.mark.slow
def test_importing_and_running_par4_changes_nothing_in_the_process():
    out = _run(
        r"""
import json, numpy as np
before = snapshot()
import par4, par4.simulation, par4.plants.mujoco
from par4.control import make_controller
from par4.simulation import Scenario, simulate
from par4.simulation.ensemble import run_ensemble
from par4.simulation.budget import freed_memory_kept
sc = Scenario(controller=make_controller("apd")).replace(duration=0.01, start=(-0.145, 0, -0.53))
simulate(sc)
simulate(sc, plant="mujoco")
run_ensemble([sc, sc.replace(start=(-0.14, 0.01, -0.53))], kernel="lockstep")
print(json.dumps({"before": before, "after": snapshot(), "kept": freed_memory_kept()}))
"""
    )
    assert _differences(out["before"], out["after"]) == {}
    assert out["kept"] is False


def test_rendering_leaves_the_environment_alone():
    out = _run(
        r"""
import json
from par4.viz.render import render_still
before = dict(os.environ)
import tempfile; render_still(tempfile.mkdtemp() + "/x.png", width=64, height=48)
print(json.dumps({"same": dict(os.environ) == before, "gl": "MUJOCO_GL" in os.environ}))
"""
    )
    assert out == {"same": True, "gl": False}


def test_the_compile_fixes_are_opt_in_and_uninstall_puts_numba_back():
    out = _run(
        r"""
import json
from par4 import compiling
import par4.simulation  # importing installs nothing
before = snapshot()
none = list(compiling.installed())
got = list(compiling.install())
during = snapshot()
compiling.uninstall()
after = snapshot()
with compiling.fixes() as inside:
    inside = list(inside)
print(json.dumps({"none": none, "got": got, "before": before, "during": during, "after": after,
                  "inside": inside, "left": list(compiling.installed()), "final": snapshot()}))
"""
    )
    assert out["none"] == []
    assert out["got"], "numba 0.68 has the source the fixes were written for"
    changed = _differences(out["before"], out["during"])
    assert {"inline_ir", "values", "live_map", "rec_list_vars", "optimize_functions", "listeners"} <= set(changed)
    assert _differences(out["before"], out["after"]) == {}
    assert out["inside"] == out["got"] and out["left"] == []
    assert _differences(out["before"], out["final"]) == {}


def test_the_noalias_option_is_known_to_numba_only_while_par4_compiles():
    out = _run(
        r"""
import json
from numba.core.cpu import CPUTargetOptions
from par4 import compiling
with compiling.target_option("par4_noalias", "noalias") as known:
    inside = hasattr(CPUTargetOptions, "par4_noalias")
print(json.dumps({"known": known, "inside": inside, "after": hasattr(CPUTargetOptions, "par4_noalias")}))
"""
    )
    assert out == {"known": True, "inside": True, "after": False}


@pytest.mark.slow
def test_numbas_own_inlining_and_analysis_tests_pass_under_the_fixes():
    """numba's test modules for what the fixes replace (the inliner, liveness), run with the fixes installed."""
    pytest.importorskip("numba.tests.test_ir_inlining")
    p = subprocess.run(
        [
            sys.executable,
            "-c",
            "from par4 import compiling; assert compiling.install()\n"
            "import sys, unittest\n"
            "names = ['numba.tests.test_ir_inlining', 'numba.tests.test_analysis']\n"
            "suite = unittest.defaultTestLoader.loadTestsFromNames(names)\n"
            "r = unittest.TextTestRunner(verbosity=0).run(suite)\n"
            "sys.exit(0 if r.wasSuccessful() and r.testsRun > 50 else 1)\n",
        ],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert p.returncode == 0, p.stderr[-4000:]


def test_the_public_namespace_is_lazy_and_complete():
    """``import par4`` imports neither NumPy nor numba; each public name resolves to its module's object."""
    out = subprocess.run(
        [
            sys.executable,
            "-c",
            "import json, sys, par4\n"
            "light = not ({'numpy', 'numba'} & set(sys.modules))\n"
            "names = sorted(set(par4.__all__) - {'__version__'})\n"
            "ok = {n: getattr(par4, n) is getattr(sys.modules[par4._PUBLIC[n]],"
            " par4._RENAMED.get(n, n)) for n in par4._PUBLIC}\n"
            "print(json.dumps({'light': light, 'ok': ok, 'all': names, 'public': sorted(par4._PUBLIC)}))",
        ],
        capture_output=True,
        text=True,
        check=True,
    )
    got = json.loads(out.stdout)
    assert got["light"] and all(got["ok"].values())
    errors = {
        "ConfigError",
        "ForwardKinematicsError",
        "SimulationError",
        "SingularityWarning",
        "SingularPoseError",
        "UnreachablePoseError",
    }
    assert set(got["all"]) == set(got["public"]) | errors
