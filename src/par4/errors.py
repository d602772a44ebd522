"""The few exceptions and warnings par4 raises, each a subclass of a built-in."""

__all__ = [
    "ConfigError",
    "UnreachablePoseError",
    "SingularPoseError",
    "SingularityWarning",
    "ForwardKinematicsError",
    "SimulationError",
    "LawError",
    "MissingDependencyError",
]


def fmt_vector(v) -> str:
    """A vector for a message: (x, y, z) with 6 significant digits."""
    import numpy as np

    return "(" + ", ".join(f"{float(a):.6g}" for a in np.ravel(v)) + ")"


def check_number(where: str, value, *, positive: bool = False, nonneg: bool = False) -> float:
    """A finite float, or a ConfigError naming ``where``, the value and what is accepted."""
    import math

    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"{where} = {value!r}: expected a finite number")
    if positive and value <= 0:
        raise ConfigError(f"{where} = {value!r}: expected a value > 0")
    if nonneg and value < 0:
        raise ConfigError(f"{where} = {value!r}: expected a value >= 0")
    return float(value)


class LawError(RuntimeError):
    """A user's controller law raised while a run ran it (as plain Python, ``--engine reference``); the
    law's own exception is the cause."""


class ConfigError(ValueError):
    """A parameter, gain, option or file value is not acceptable.

    The message names the input (with its path in a file), the value and what
    would be accepted.
    """


class UnreachablePoseError(ValueError):
    """A plate pose that at least one arm cannot reach."""

    def __init__(self, message: str, pose=None, arm: int | None = None):
        super().__init__(message)
        self.pose = pose
        self.arm = arm


class SingularPoseError(ValueError):
    """A pose at (or numerically at) a kinematic singularity."""

    def __init__(self, message: str, pose=None, condition: float | None = None):
        super().__init__(message)
        self.pose = pose
        self.condition = condition


class SingularityWarning(UserWarning):
    """A pose close to a singularity: J_m is ill-conditioned."""


class ForwardKinematicsError(ValueError):
    """Joint angles that no plate pose satisfies (or Newton did not converge)."""


class SimulationError(RuntimeError):
    """A simulation could not be set up or run."""


class MissingDependencyError(RuntimeError):
    """An optional dependency a command needs is not installed; the message names the extra to install."""


def read_toml(path, what: str) -> dict:
    """Parse a TOML file, turning a missing file or bad syntax into a ConfigError naming it."""
    import tomllib
    from pathlib import Path

    path = Path(path)
    try:
        return tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{what} file {str(path)!r}: no such file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{what} file {str(path)!r}: not valid TOML ({exc})") from None
    except IsADirectoryError:
        raise ConfigError(f"{what} file {str(path)!r}: is a directory; expected a TOML file") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{what} file {str(path)!r}: not text (a TOML file is UTF-8)") from None
    except OSError as exc:
        raise ConfigError(f"{what} file {str(path)!r}: cannot read it ({exc.strerror or exc})") from None
