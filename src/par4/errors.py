"""The few exceptions and warnings par4 raises, each a subclass of a built-in."""

__all__ = [
    "Par4Error",
    "ConfigError",
    "UnreachablePoseError",
    "SingularPoseError",
    "SingularityWarning",
    "PerformanceWarning",
    "StudyWarning",
    "ForwardKinematicsError",
    "SimulationError",
    "LawError",
    "InputFileError",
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


class Par4Error(Exception):
    """The base of par4's own exceptions: an input, a file or a run that par4 refuses, in words.

    Each also derives from the built-in it refines (``ConfigError`` is a
    ``ValueError``), so ``except ValueError`` still catches it.  The
    ``par4`` command prints one of these as one line and exits with status 2;
    any other exception out of a command is a defect of par4 (status 3).
    """


class LawError(Par4Error, RuntimeError):
    """A user's controller law raised while a run ran it (as plain Python, ``--engine reference``); the
    law's own exception is the cause."""


class ConfigError(Par4Error, ValueError):
    """A parameter, gain, option or file value is not acceptable.

    The message names the input (with its path in a file), the value and what
    would be accepted.
    """


class UnreachablePoseError(Par4Error, ValueError):
    """A plate pose that at least one arm cannot reach."""

    def __init__(self, message: str, pose=None, arm: int | None = None):
        super().__init__(message)
        self.pose = pose
        self.arm = arm


class SingularPoseError(Par4Error, ValueError):
    """A pose at (or numerically at) a kinematic singularity."""

    def __init__(self, message: str, pose=None, condition: float | None = None):
        super().__init__(message)
        self.pose = pose
        self.condition = condition


class InputFileError(Par4Error, FileNotFoundError):
    """A file or directory given as an input that is missing or is not what the command reads."""


class StudyWarning(UserWarning):
    """A study that runs but may not measure what it means to: inputs that vary nothing, say."""


class PerformanceWarning(UserWarning):
    """A run that works but slower than it could: a user's law that allocates, say (the message says why)."""


class SingularityWarning(UserWarning):
    """A pose close to a singularity: J_m is ill-conditioned."""


class ForwardKinematicsError(Par4Error, ValueError):
    """Joint angles that no plate pose satisfies (or Newton did not converge)."""


class SimulationError(Par4Error, RuntimeError):
    """A simulation could not be set up or run."""


class MissingDependencyError(Par4Error, RuntimeError):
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
