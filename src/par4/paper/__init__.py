"""The paper's application, built on par4's public API: its reproduction and the model's validation.

* :mod:`par4.paper.reproduce` -- the tables and figures of the paper ("Design of
  Augmented Nonlinear PD Controller of Delta/Par4-Like Robot", Humaidi and
  Abdulkareem, 2019) on par4's defaults, and the study of which of its unstated
  assumptions its numbers depend on (``par4 reproduce``, ``par4 study reproduce``).
* :mod:`par4.paper.validation` -- the simplified model against the MuJoCo plant
  (``par4 validate``).

The library (model, control, plants, simulation, studies) does not import this
package.
"""
