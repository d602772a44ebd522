"""Plants the closed loop can run on.

* ``model`` -- par4's simplified model (eqs 14-15), integrated by the
  simulator itself (:mod:`par4.simulation.loop` and :mod:`par4.simulation.engine`);
* ``mujoco`` -- an independent multibody model in MuJoCo generated from the
  robot description (:mod:`par4.plants.mujoco`).

Select one with ``Settings(plant=...)`` or ``par4 simulate --plant``.  Both
give the same :class:`~par4.simulation.results.SimulationResult`.
"""
