"""Named distributions over scenario keys, for ensembles (Monte Carlo) and robust tuning.

A distribution is a table of a study spec::

    [distributions."simulation.start[0]"]   # x of the start, nudged
    dist = "uniform"                         # normal | uniform | loguniform | choice | integers
    low = -1e-9
    high = 1e-9
    mode = "offset"                          # absolute (default) | offset | relative

``mode`` says what the draw is: ``absolute``, the value itself; ``offset``,
added to the base scenario's value; ``relative``, a fraction of it
(value = base (1 + draw)).  A vector value (a gain, ``simulation.start``)
takes one draw on every element; ``KEY[i]`` names one element.

Every draw comes from a NumPy generator seeded by the study seed and the
sample id alone (:func:`sample_rng`), so a sample's inputs never depend on
which worker runs it, on the number of workers or on the order of the runs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from par4.errors import ConfigError

__all__ = ["Distribution", "DISTRIBUTIONS", "MODES", "parse_distribution", "sample_rng"]

#: Distribution names and their parameters.
DISTRIBUTIONS = {
    "normal": ("mean", "std"),
    "uniform": ("low", "high"),
    "loguniform": ("low", "high"),
    "choice": ("values",),
    "integers": ("low", "high"),
}
#: How a draw becomes the key's value.
MODES = ("absolute", "offset", "relative")

#: Streams of :func:`sample_rng`: one per use, so that they never share draws.
STREAMS = {"ensemble": 0, "tune": 1, "evaluate": 2}


def sample_rng(seed: int, sample_id: int, stream: str = "ensemble") -> np.random.Generator:
    """The generator of one sample: ``SeedSequence(seed, spawn_key=(stream, sample_id))``.

    Parameters
    ----------
    seed : int
        The study seed.
    sample_id : int
        The sample's id (its index in the study).
    stream : str
        ``ensemble`` (a study's samples), ``tune`` (the ensemble a tuning
        objective averages over) or ``evaluate`` (fresh samples that compare
        tuned controllers).
    """
    ss = np.random.SeedSequence(int(seed), spawn_key=(STREAMS[stream], int(sample_id)))
    return np.random.Generator(np.random.PCG64(ss))


@dataclass(frozen=True)
class Distribution:
    """One named distribution over a scenario key.

    Parameters
    ----------
    key : str
        The scenario key it draws (``simulation.start[0]``, ``controller.kp``,
        ``robot.m_tp``, ``mujoco.payload``, ...).
    dist : str
        One of :data:`DISTRIBUTIONS`.
    params : dict
        The distribution's parameters (``mean``/``std``, ``low``/``high``,
        ``values`` and optional ``weights``).
    mode : str
        One of :data:`MODES`.
    """

    key: str
    dist: str
    params: dict
    mode: str = "absolute"

    def draw(self, rng: np.random.Generator) -> Any:
        """One draw (before ``mode`` is applied)."""
        p = self.params
        if self.dist == "normal":
            return float(rng.normal(p["mean"], p["std"]))
        if self.dist == "uniform":
            return float(rng.uniform(p["low"], p["high"]))
        if self.dist == "loguniform":
            return float(math.exp(rng.uniform(math.log(p["low"]), math.log(p["high"]))))
        if self.dist == "integers":
            return int(rng.integers(p["low"], p["high"], endpoint=True))
        values = p["values"]
        i = int(rng.choice(len(values), p=p.get("weights")))
        return values[i]

    def value(self, draw, base):
        """The key's value for a draw, given the base scenario's value."""
        if self.mode == "absolute":
            return draw
        if base is None:
            raise ConfigError(
                f"distributions.{self.key}.mode = {self.mode!r}: {self.key} is not set in the base scenario "
                "(None), so there is nothing to draw around; give it a value in [scenario], or accepted: absolute"
            )
        if isinstance(base, (str, bytes, bool)):
            raise ConfigError(
                f"distributions.{self.key}.mode = {self.mode!r}: {self.key} = {base!r} in the base scenario is "
                "not a number; accepted: absolute"
            )
        b = np.asarray(base, dtype=float)
        v = b + draw if self.mode == "offset" else b * (1.0 + draw)
        return float(v) if v.ndim == 0 else tuple(float(a) for a in v)


def _number(where, v, *, positive=False):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ConfigError(f"{where} = {v!r}: expected a finite number")
    if positive and v <= 0:
        raise ConfigError(f"{where} = {v!r}: expected a value > 0")
    return v


def parse_distribution(key: str, table: Any) -> Distribution:
    """Check one ``[distributions."KEY"]`` table and build its :class:`Distribution`."""
    w = f"distributions.{key}"
    if not isinstance(table, dict):
        raise ConfigError(
            f"{w} = {table!r}: expected a table with dist = {' | '.join(DISTRIBUTIONS)} and its parameters"
        )
    t = dict(table)
    dist = t.pop("dist", None)
    if dist not in DISTRIBUTIONS:
        raise ConfigError(f"{w}.dist = {dist!r}: choose one of {', '.join(DISTRIBUTIONS)}")
    mode = t.pop("mode", "absolute")
    if mode not in MODES:
        raise ConfigError(f"{w}.mode = {mode!r}: choose one of {', '.join(MODES)}")
    accepted = DISTRIBUTIONS[dist] + (("weights",) if dist == "choice" else ())
    for k in t:
        if k not in accepted:
            raise ConfigError(f"{w}.{k}: unknown parameter of {dist}; accepted: dist, mode, {', '.join(accepted)}")
    for k in DISTRIBUTIONS[dist]:
        if k not in t:
            raise ConfigError(f"{w}.{k}: missing; {dist} needs {', '.join(DISTRIBUTIONS[dist])}")
    if dist == "normal":
        _number(f"{w}.mean", t["mean"])
        if _number(f"{w}.std", t["std"]) < 0:
            raise ConfigError(f"{w}.std = {t['std']!r}: expected a value >= 0")
    elif dist in ("uniform", "loguniform", "integers"):
        lo = _number(f"{w}.low", t["low"], positive=dist == "loguniform")
        hi = _number(f"{w}.high", t["high"], positive=dist == "loguniform")
        if hi < lo:
            raise ConfigError(f"{w}.high = {hi!r}: expected a value >= low = {lo!r}")
        if dist == "integers" and not (float(lo).is_integer() and float(hi).is_integer()):
            raise ConfigError(f"{w}: low = {lo!r}, high = {hi!r}: expected integers")
        if dist == "integers":
            t["low"], t["high"] = int(lo), int(hi)
            for k in ("low", "high"):
                if not -(2**63) <= t[k] < 2**63 - 1:
                    raise ConfigError(
                        f"{w}.{k} = {t[k]!r}: expected an integer of magnitude below 2**63 (9.2e18), what the "
                        "generator draws"
                    )
    else:
        vals = t["values"]
        if not isinstance(vals, list) or not vals:
            raise ConfigError(f"{w}.values = {vals!r}: expected a non-empty list")
        if "weights" in t:
            wts = t["weights"]
            if (
                not isinstance(wts, list)
                or len(wts) != len(vals)
                or not all(_number(f"{w}.weights", x) >= 0 for x in wts)
                or sum(wts) <= 0
            ):
                raise ConfigError(f"{w}.weights = {wts!r}: expected {len(vals)} numbers >= 0, not all 0")
            s = float(sum(wts))
            t["weights"] = [float(x) / s for x in wts]
        if mode != "absolute" and not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals):
            raise ConfigError(f"{w}.mode = {mode!r}: offset and relative need numeric values")
    return Distribution(key=key, dist=dist, params=t, mode=mode)
