"""Closed-loop simulation: the scenario, the loop written once, its kernels, the run, the results.

* :mod:`par4.simulation.scenario` -- a run's configuration and its TOML file;
* :mod:`par4.simulation.loop` -- the closed loop around any plant;
* :mod:`par4.simulation.kernels` -- the loop specialised per controller and plant;
* :mod:`par4.simulation.engine` -- :func:`simulate`, the one entry point;
* :mod:`par4.simulation.results` -- the result type and the metrics.
"""

from par4.simulation.engine import simulate
from par4.simulation.results import Metrics, SimulationResult
from par4.simulation.scenario import Scenario, Settings

__all__ = ["simulate", "Scenario", "Settings", "SimulationResult", "Metrics"]
