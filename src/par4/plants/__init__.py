"""Plants the closed loop runs on, behind one interface (:mod:`par4.plants.base`).

* ``model`` -- par4's simplified model (eqs 14-15) with RK4, compiled with the
  loop (:mod:`par4.plants.model`); with an adaptive ``method`` the same model
  under scipy's solvers;
* ``mujoco`` -- an independent multibody model in MuJoCo generated from the
  robot description (:mod:`par4.plants.mujoco`).

Select one with ``Settings(plant=...)`` or ``par4 simulate --plant``.  Both
give the same :class:`~par4.simulation.results.SimulationResult`.
"""

from par4.plants.base import PLANTS, PlantType, plant_type, register_plant
from par4.plants.model import ADAPTIVE, MODEL
from par4.plants.mujoco import MUJOCO

register_plant(MODEL)
register_plant(MUJOCO)

__all__ = ["PLANTS", "PlantType", "plant_type", "register_plant", "plant_for", "MODEL", "ADAPTIVE", "MUJOCO"]


def plant_for(scenario) -> PlantType:
    """The plant a scenario runs on: ``settings.plant``, or the adaptive model for an adaptive method."""
    s = scenario.settings
    kind = plant_type(s.plant)
    if kind is MODEL and s.method != "rk4":
        return ADAPTIVE
    return kind
