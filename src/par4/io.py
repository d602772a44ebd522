"""Output files that are complete or absent: atomic directories, a writer's lock, strict JSON.

Every output directory par4 writes is built in a temporary sibling
(``.NAME.tmp-XXXX``) and renamed into place when it is complete, so an
interrupted or failed write leaves nothing behind, and a reader never sees a
half-written directory.  While a command writes ``NAME`` it holds a lock
(``.NAME.lock``, an ``flock`` the kernel releases if the process dies): a
second writer is refused at once rather than mixing its files with the first
one's.  An existing non-empty directory is refused unless ``overwrite``.

>>> import tempfile, pathlib
>>> d = pathlib.Path(tempfile.mkdtemp()) / "run"
>>> with atomic_directory(d) as tmp:
...     _ = (tmp / "a.json").write_text(dumps({"x": float("nan")}))
>>> (d / "a.json").read_text()
'{"x": null}'
"""

from __future__ import annotations

import contextlib
import errno
import json
import math
import os
import shutil
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from par4.errors import ConfigError

__all__ = [
    "OutputError",
    "out_dir",
    "needs_command",
    "atomic_directory",
    "write_atomic",
    "temporary_sibling",
    "output_lock",
    "output_target",
    "check_output_dir",
    "dumps",
    "sanitize",
    "append_line",
    "drop_torn_line",
    "interrupt_status",
    "sigterm_as_sigint",
    "die_with_parent",
]


class OutputError(ConfigError):
    """An output directory that cannot be written: not empty, a file, or being written by another process."""


def sanitize(obj: Any) -> Any:
    """A JSON-ready copy: NaN and infinities become None, numpy scalars and arrays plain Python."""
    if isinstance(obj, dict):
        return {str(k): sanitize(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [sanitize(v) for v in obj]
    np = sys.modules.get("numpy")  # a numpy object exists only where numpy is loaded: io does not load it
    if np is not None:
        if isinstance(obj, np.ndarray):
            return sanitize(obj.tolist())
        if isinstance(obj, np.bool_):
            return bool(obj)
        if isinstance(obj, np.integer):
            return int(obj)
        if isinstance(obj, np.floating):
            f = float(obj)
            return f if math.isfinite(f) else None
    if isinstance(obj, bool):
        return obj
    if isinstance(obj, int):
        return int(obj)
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    return obj


def dumps(obj: Any, **kw) -> str:
    """Strict JSON (RFC 8259): non-finite numbers are written as ``null``, never ``NaN``/``Infinity``."""
    return json.dumps(sanitize(obj), allow_nan=False, **kw)


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


#: The process's umask when par4 was imported: the permissions a file or directory made by open() or
#: mkdir() would get.  tempfile makes its files 0600 and its directories 0700, which an output must not keep.
_UMASK = _umask()


#: The errors of a directory that takes no new entry for want of rights (a full disk stays an OSError).
_UNWRITABLE = (errno.EACCES, errno.EPERM, errno.EROFS)


def _cannot_write(path: Path, parent: Path, exc: OSError) -> OutputError:
    """An OutputError naming the path the user gave and why its directory takes no new entry."""
    return OutputError(
        f"{str(path)!r}: cannot write it: its directory {str(parent) or '.'!r} takes no new file "
        f"({exc.strerror or type(exc).__name__}); choose a directory you can write"
    )


def temporary_sibling(path: str | Path) -> Path:
    """A new empty directory next to ``path`` (``.NAME.tmp-XXXX``), with the permissions mkdir would give it."""
    path = Path(path)
    try:
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.tmp-", dir=path.parent))
    except OSError as exc:  # the user's path and the reason, not the temporary name par4 chose
        if exc.errno not in _UNWRITABLE:
            raise
        raise _cannot_write(path, path.parent, exc) from None
    with contextlib.suppress(OSError):  # a file system without modes (vfat, some mounts): as it comes
        os.chmod(tmp, 0o777 & ~_UMASK)
    return tmp


def write_atomic(path: str | Path, text: str | bytes) -> Path:
    """Write a file through a temporary sibling and ``os.replace``: readers see the old or the new file."""
    path = Path(path)
    try:
        mode = path.stat().st_mode & 0o777  # a file replaced keeps its mode
    except OSError:
        mode = 0o666 & ~_UMASK  # a new one gets open()'s, not tempfile's 0600
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.tmp-", dir=path.parent)
    except OSError as exc:
        if exc.errno not in _UNWRITABLE:
            raise
        raise _cannot_write(path, path.parent, exc) from None
    try:
        with contextlib.suppress(OSError):  # a file system without modes: as it comes
            os.fchmod(fd, mode)
        with os.fdopen(fd, "wb") as fh:
            fh.write(text.encode() if isinstance(text, str) else text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    return path


def append_line(path: str | Path, line: str) -> None:
    """Append one whole line and ``fsync`` it, or nothing: a write cut short (a full disk) is undone.

    A reader keeps only lines that end in a newline; a file left with a part
    of a line at its end (by an older writer, or a crash in the write) is
    repaired by :func:`drop_torn_line` before anything is appended to it.  An
    error is an OSError naming ``path``.
    """
    data = (line.rstrip("\n") + "\n").encode()
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        before = os.fstat(fd).st_size
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view) :]
            os.fsync(fd)
        except OSError as exc:
            with contextlib.suppress(OSError):
                os.ftruncate(fd, before)  # no part of the line stays
            raise OSError(exc.errno, exc.strerror or str(exc), str(path)) from None
    finally:
        os.close(fd)


def drop_torn_line(path: str | Path) -> int:
    """Cut a last line that does not end in a newline off ``path`` (what a write cut short left); bytes cut."""
    path = Path(path)
    try:
        with open(path, "rb+") as fh:
            data = fh.read()
            if not data or data.endswith(b"\n"):
                return 0
            keep = data.rfind(b"\n") + 1
            fh.truncate(keep)
            fh.flush()
            os.fsync(fh.fileno())
            return len(data) - keep
    except FileNotFoundError:
        return 0


def format_number(v, spec: str = ".4g", scale: float = 1.0) -> str:
    """A figure formatted with ``spec`` (times ``scale``), or ``n/a`` where it has no value.

    The one text of an undefined figure (a run of fewer than two samples, a
    metric that diverged): None, NaN and +-inf read ``n/a``, as :func:`dumps`
    writes them ``null``.  Ints and NumPy scalars are figures too.
    """
    try:
        x = float(v)
    except (TypeError, ValueError):  # None
        return "n/a"
    return format(scale * x, spec) if math.isfinite(x) else "n/a"


class sigint_deferred:
    """Hold SIGINT off in this block; a Ctrl-C that lands in it is raised, as KeyboardInterrupt, when it ends.

    For work that must happen whole or not at all (a batch's row saved and
    counted) and for a study's local cluster as it starts, whose workers must
    not see a Ctrl-C (the study stops them in order) while the study must not
    lose one: ignoring the signal (``SIG_IGN``) discarded a Ctrl-C typed then,
    and the study ran to its end.  So in the block SIGINT's handler records it (the
    signal may land on any thread that does not block it: OpenBLAS's, for
    one), and this thread blocks it, so that the processes started in the
    block inherit it blocked (a spawned worker keeps a signal mask across
    ``exec``, not a handler) as do the threads (a Ctrl-C reaches the main
    thread only).  multiprocessing's resource tracker, started on first
    need by a thread that spawns, unblocks SIGINT in that thread: a study's
    cluster starts it beforehand (``par4.studies.runner``).
    Where SIGINT was ignored by whoever started this process (``cmd &``),
    it stays ignored.  Outside the main thread the block does
    nothing: Python delivers signals to the main thread only.
    """

    def __enter__(self):
        import signal

        self.hit = self.active = False
        self.old_handler = self.old_mask = None
        try:
            self.old_handler = signal.signal(signal.SIGINT, self._record)
        except ValueError:  # not the main thread
            return self
        self.active = True
        if self.old_handler is signal.SIG_IGN:
            signal.signal(signal.SIGINT, signal.SIG_IGN)
        if hasattr(signal, "pthread_sigmask"):
            self.old_mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
        return self

    def _record(self, signum, frame) -> None:
        self.hit = True

    def __exit__(self, exc_type, *exc):
        import signal

        if self.old_mask is not None:
            if hasattr(signal, "sigtimedwait") and signal.sigtimedwait({signal.SIGINT}, 0) is not None:
                self.hit = True  # one sent to this thread while it was blocked: taken here, not raised twice
            signal.pthread_sigmask(signal.SIG_SETMASK, self.old_mask)
        if self.active:  # the handler before (None: one installed from C, put back as Python's default)
            old = self.old_handler if self.old_handler is not None else signal.default_int_handler
            signal.signal(signal.SIGINT, old)
            if self.hit and exc_type is None and self.old_handler is not signal.SIG_IGN:
                raise KeyboardInterrupt
        return False


#: The signals that have interrupted this process's command, in order (see :func:`sigterm_as_sigint`).
_interrupts: list[int] = []


def interrupt_status() -> int:
    """The exit status of an interrupted command: 143 if a SIGTERM interrupted it, else 130 (Ctrl-C)."""
    import signal

    term = getattr(signal, "SIGTERM", None)
    return 128 + (term if term is not None and term in _interrupts else signal.SIGINT)


@contextlib.contextmanager
def sigterm_as_sigint() -> Iterator[None]:
    """In this block a SIGTERM acts as a Ctrl-C: whatever handles SIGINT at that moment handles it.

    So a command stopped by ``kill`` (a scheduler's time limit, a service
    manager) ends as one stopped by Ctrl-C: what finished is kept, a study
    or batch stops resumably, and :func:`interrupt_status` then gives 143.
    Where SIGINT has no Python handler (ignored, by ``cmd &``), a SIGTERM
    raises KeyboardInterrupt.  Outside the main thread the block does nothing.
    """
    import signal

    term = getattr(signal, "SIGTERM", None)
    ignored = signal.getsignal(signal.SIGINT) is signal.SIG_IGN  # by whoever started us: SIGTERM still ends us

    def on_term(signum, frame):
        _interrupts.append(signum)
        handler = signal.getsignal(signal.SIGINT)
        if callable(handler):
            handler(signal.SIGINT, frame)
        elif handler is not signal.SIG_IGN or ignored:  # ignored for now (workers being stopped): so is this
            raise KeyboardInterrupt

    old = None
    try:
        if term is not None and signal.getsignal(term) is not signal.SIG_IGN:  # ignored by our starter: kept so
            old = signal.signal(term, on_term)
    except ValueError:  # not the main thread
        old = None
    try:
        yield
    finally:
        if old is not None and term is not None:
            signal.signal(term, old)


def die_with_parent(parent: int | None = None) -> None:
    """Have the kernel kill this process (SIGKILL) when its parent dies, whatever killed the parent.

    For a worker process (a pool's initializer, a local cluster's worker):
    without it, a parent killed by SIGKILL leaves its workers running, holding
    the output's lock, for as long as their task takes.  ``parent``: the pid
    the parent had (a pool passes its own); where the parent has already gone,
    this process ends now.  Linux only (``prctl(PR_SET_PDEATHSIG)``); elsewhere
    it does nothing.
    """
    import signal
    import sys

    if not sys.platform.startswith("linux"):
        return
    expected = os.getppid() if parent is None else parent
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(1, int(signal.SIGKILL), 0, 0, 0) != 0:  # PR_SET_PDEATHSIG = 1
            return
    except (OSError, AttributeError):  # no libc to call
        return
    if os.getppid() != expected:  # the parent died before the request: nobody will send the signal
        os.kill(os.getpid(), signal.SIGKILL)


def output_target(path: str | Path, what: str = "--out") -> Path:
    """The directory an output path names: itself, or a symbolic link's target (written there; the link stays).

    A link whose target does not exist is refused (an OutputError): writing
    it would replace the link with a new directory.
    """
    p = Path(path)
    if not p.is_symlink():
        return p
    target = Path(os.path.realpath(p))
    if not target.exists():
        raise OutputError(
            f"{what} {str(p)!r}: a symbolic link to {str(target)!r}, which does not exist; create the directory "
            "it points to, or choose another"
        )
    return target


@contextlib.contextmanager
def output_lock(path: str | Path, what: str = "--out") -> Iterator[None]:
    """Hold the writer's lock of output ``path`` (``.NAME.lock`` beside it); refuse if another process holds it.

    The lock is re-entrant within a process: a command that claims its
    ``--out`` before a long run (so that a second par4 is refused at once,
    not after the run) still saves through :func:`atomic_directory`.
    """
    path = output_target(path, what)
    key = str(path.resolve())
    if key in _held_locks:
        _held_locks[key] += 1
        try:
            yield
        finally:
            _held_locks[key] -= 1
        return
    with _exclusive_lock(path, what):
        _held_locks[key] = 1
        try:
            yield
        finally:
            del _held_locks[key]


#: Output locks this process holds (resolved path -> depth).
_held_locks: dict[str, int] = {}


@contextlib.contextmanager
def _exclusive_lock(path: Path, what: str) -> Iterator[None]:
    import fcntl

    lock = path.parent / f".{path.name}.lock"
    while True:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:  # a file where a folder should be, no permission, a read-only file system
            bad = f" ({exc.filename})" if exc.filename and str(exc.filename) != str(lock) else ""
            raise OutputError(
                f"{what} {str(path)!r}: cannot write there: {exc.strerror or exc}{bad}; choose another directory"
            ) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            os.close(fd)
            if exc.errno in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                raise OutputError(
                    f"{what} {str(path)!r}: another par4 process is writing this directory; "
                    "wait for it or choose another directory"
                ) from None
            raise
        # the lock file may have been removed by the previous holder between open and flock
        try:
            same = os.stat(lock).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    try:
        yield
    finally:
        with contextlib.suppress(OSError):
            os.unlink(lock)
        os.close(fd)


def check_output_dir(path: str | Path, *, overwrite: bool = False, what: str = "--out") -> None:
    """Refuse a path that is a file, or a non-empty directory unless ``overwrite``."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OutputError(f"{what} {str(path)!r}: exists and is not a directory")
    if path.is_dir() and any(path.iterdir()) and not overwrite:
        raise OutputError(
            f"{what} {str(path)!r}: the directory exists and is not empty; "
            "give --overwrite (overwrite=True in Python) to replace it, or choose another directory"
        )


def install_directory(tmp: Path, path: Path) -> None:
    """Rename the complete directory ``tmp`` to ``path``, replacing what is there."""
    old = None
    if path.is_dir():
        try:
            path.rmdir()  # empty: simply replaced
        except OSError:
            old = Path(tempfile.mkdtemp(prefix=f".{path.name}.old-", dir=path.parent))
            os.rename(path, old / "d")
    os.rename(tmp, path)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


@contextlib.contextmanager
def atomic_directory(
    path: str | Path, *, overwrite: bool = False, what: str = "--out", lock: bool = True
) -> Iterator[Path]:
    """Build output directory ``path`` in a temporary sibling; rename it into place on success.

    Parameters
    ----------
    path : str or Path
        The directory to write.
    overwrite : bool
        Replace an existing non-empty directory (refused otherwise).
    what : str
        How the path was given, for messages (``--out``).
    lock : bool
        Hold the writer's lock (:func:`output_lock`) while writing.

    Yields
    ------
    Path
        The temporary directory to write into.  If the block raises (an
        error, Ctrl-C), the temporary directory is removed and ``path`` is
        left as it was.
    """
    path = output_target(path, what)
    ctx = output_lock(path, what) if lock else contextlib.nullcontext()
    with ctx:
        check_output_dir(path, overwrite=overwrite, what=what)
        tmp = temporary_sibling(path)
        try:
            yield tmp
            install_directory(tmp, path)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise


def out_dir(text: str) -> str:
    """The argparse type of every ``--out DIR``: a non-empty name (``--out ''`` would write nothing, silently)."""
    import argparse

    if not text.strip():
        raise argparse.ArgumentTypeError(f"{text!r}: expected a directory name")
    return text


def needs_command(parser, commands):
    """The handler of a command given without its sub-command (``par4 config``): it refuses in one line,
    naming the sub-commands (a ConfigError, which the command line prints as its error)."""

    def handler(args) -> int:
        raise ConfigError(f"choose a command: {' | '.join(commands)} ({parser.prog} COMMAND --help says more)")

    return handler
