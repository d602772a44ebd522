"""A study's output directory: its spec, a Parquet dataset of rows appended per finished chunk, optuna's storage.

Layout::

    DIR/study.json              the spec (as plain data), its digest, the par4 version
    DIR/rows/<phase>-<key>.parquet one file per finished chunk of runs, written atomically
    DIR/optuna.journal          tuning state (kind = "tune"), optuna's JournalFileStorage
    DIR/best/<controller>.toml  tuned gains as scenario files (kind = "tune")

A chunk's file appears (by an atomic rename) only once every run of the chunk
has finished, so an interrupted study keeps every chunk it finished and
``--resume`` redoes only the others.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections import Counter
from pathlib import Path

from par4.errors import ConfigError

__all__ = ["StudyStore", "load", "PHASES"]

#: Phases of a study's rows, in the order :func:`load` sorts them.
PHASES = ("ensemble", "grid", "tune", "evaluate")


class StudyStore:
    """The files of one study.

    Parameters
    ----------
    directory : str or Path
        The output directory.
    """

    def __init__(self, directory: str | Path):
        self.dir = Path(directory)
        self.rows_dir = self.dir / "rows"

    @property
    def spec_path(self) -> Path:
        return self.dir / "study.json"

    def exists(self) -> bool:
        """Whether the directory already holds a study."""
        return self.spec_path.exists()

    def read_spec(self) -> dict:
        """The stored ``study.json``: a study's, or a ConfigError that names the file and what is wrong with it."""
        where = str(self.spec_path)
        try:
            stored = json.loads(self.spec_path.read_text())
        except OSError as exc:
            raise ConfigError(f"{where}: cannot read it ({exc.strerror or exc})") from None
        except (ValueError, UnicodeDecodeError) as exc:  # JSONDecodeError is a ValueError
            raise ConfigError(
                f"{where}: not a study's study.json ({exc}); it is written by par4 study run: restore it, "
                "or run the study again into a new directory"
            ) from None
        spec = stored.get("spec") if isinstance(stored, dict) else None
        study = spec.get("study") if isinstance(spec, dict) else None
        if not (isinstance(study, dict) and {"kind", "controllers", "samples"} <= set(study)):
            raise ConfigError(
                f"{where}: not a study's study.json (no spec with its [study] kind, controllers and samples); "
                "it is written by par4 study run: restore it, or run the study again into a new directory"
            )
        return stored

    def open(self, spec, *, resume: bool) -> None:
        """Create the study's files, or check that a resumed study has the same spec.

        Raises
        ------
        ConfigError
            If the directory holds a study and ``resume`` is False, or holds
            another study (a different spec digest) and ``resume`` is True.  A
            grid or ensemble resumed with more samples and an otherwise equal
            spec is the same study, grown.
        """
        if self.exists():
            stored = self.read_spec()
            if not resume:
                raise ConfigError(
                    f"--out {str(self.dir)!r}: the directory already holds a study "
                    f"({stored.get('spec', {}).get('study', {}).get('name')!r}); "
                    "pass --resume to continue it, or choose another directory"
                )
            _check_same_code(self.dir, stored, spec)
            grows = (
                spec.kind != "tune"
                and stored.get("growth_digest") == spec.growth_digest()
                and spec.samples >= stored["spec"]["study"]["samples"]
            )
            if grows and stored.get("digest") != spec.digest():
                self._write_spec(spec)  # the same study, more samples: the stored ones are kept
            elif (
                spec.kind != "tune"
                and stored.get("growth_digest") == spec.growth_digest()
                and spec.samples < stored["spec"]["study"]["samples"]
            ):
                n = stored["spec"]["study"]["samples"]
                raise ConfigError(
                    f"--resume {str(self.dir)!r}: the study has {n} samples and --samples asks for {spec.samples}; "
                    f"a study grows but does not shrink: resume with --samples {n} or more"
                )
            elif stored.get("digest") != spec.digest():
                raise ConfigError(
                    f"--resume {str(self.dir)!r}: the directory holds another study (spec digest "
                    f"{stored.get('digest', '?')[:12]}, this spec {spec.digest()[:12]}); "
                    "resume with the same spec and --samples"
                )
        else:
            if self.dir.exists() and not self.dir.is_dir():
                raise ConfigError(f"--out {str(self.dir)!r}: exists and is not a directory; choose a directory")
            if self.dir.is_dir() and any(self.dir.iterdir()):
                raise ConfigError(
                    f"--out {str(self.dir)!r}: the directory is not empty and holds no study; "
                    "choose a new or empty directory"
                )
            self.made_dir = not self.dir.exists()
            try:
                self.dir.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise ConfigError(f"--out {str(self.dir)!r}: cannot create it ({exc.strerror or exc})") from None
            try:
                self._write_spec(spec)
                self.created = True
                self.rows_dir.mkdir(exist_ok=True)
            except OSError as exc:
                if self.created:
                    self.discard()
                elif self.made_dir:
                    with contextlib.suppress(OSError):
                        self.dir.rmdir()
                raise ConfigError(f"--out {str(self.dir)!r}: cannot write there ({exc.strerror or exc})") from None
            return
        try:
            self.rows_dir.mkdir(exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"--out {str(self.dir)!r}: cannot write there ({exc.strerror or exc})") from None

    #: Whether :meth:`open` created the study (rather than finding it to resume), and its directory.
    created = made_dir = False

    def discard(self) -> bool:
        """Remove a study :meth:`open` created and nothing ran in (a refused executor); True if removed.

        Only what ``open`` made goes (``study.json``, an empty ``rows/``, the
        directory if it made it and nothing else is in it): a retry finds no study.
        """
        if not self.created or not self.dir.is_dir():
            return False
        others = [p for p in self.dir.iterdir() if p.name not in (self.spec_path.name, self.rows_dir.name)]
        if others or (self.rows_dir.exists() and any(self.rows_dir.iterdir())):
            return False  # something ran (rows, tuning state): the study stays, resumable
        if self.rows_dir.exists():
            self.rows_dir.rmdir()
        self.spec_path.unlink(missing_ok=True)
        if self.made_dir:
            try:
                self.dir.rmdir()
            except OSError:  # something else appeared in it: leave the directory
                pass
        self.created = False
        return True

    def _write_spec(self, spec) -> None:
        from par4 import __version__

        _atomic_write(
            self.spec_path,
            json.dumps(
                {
                    "par4_version": __version__,
                    "versions": _library_versions(spec.kind == "tune"),
                    "user_code": spec.user_code(),
                    "digest": spec.digest(),
                    "growth_digest": spec.growth_digest(),
                    "spec": spec.to_dict(),
                },
                indent=1,
            ).encode(),
        )

    def chunk_path(self, phase: str, key: str) -> Path:
        return self.rows_dir / f"{phase}-{key}.parquet"

    def done(self, phase: str) -> set[str]:
        """Keys of the finished chunks of a phase."""
        if not self.rows_dir.exists():
            return set()
        n = len(phase) + 1
        return {p.stem[n:] for p in self.rows_dir.glob(f"{phase}-*.parquet")}

    def write_chunk(self, phase: str, key: str, rows: list[dict]) -> Path:
        """Write one finished chunk's rows (atomically: a temporary file, then a rename).

        The columns are the rows' keys in order of first appearance (a row may
        lack a key: its cell is null), each typed by pyarrow from its values
        without building a DataFrame first (half the time, in the process that
        collects the rows).  NaN and None are nulls, as pandas' writer stored
        them (a refused run's metrics: a Parquet reader's aggregates skip
        them); an integer column with a missing value is int64 with nulls
        where pandas stored float64.  :func:`load` gives the same frames.
        """
        import pyarrow as pa
        import pyarrow.parquet as pq

        path = self.chunk_path(phase, key)
        names = list(dict.fromkeys(k for r in rows for k in r))
        table = pa.table({k: _column([r.get(k) for r in rows]) for k in names})
        meta = {**self.identity(), "phase": phase, "key": key, "runs": len(rows), "rows": _content_digest(table)}
        table = table.replace_schema_metadata({**(table.schema.metadata or {}), CHUNK_META: json.dumps(meta)})
        tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
        try:
            pq.write_table(table, tmp, write_page_checksum=True)  # a flipped bit is found when it is read
            os.replace(tmp, path)
        except OSError as exc:  # a full disk, a directory made read-only: the study stops, what is stored stays
            with contextlib.suppress(OSError):
                tmp.unlink()
            reason = getattr(exc, "strerror", None) or " ".join(str(exc).split())
            raise ConfigError(
                f"--out {str(self.dir)!r}: cannot store the rows of chunk {phase}-{key} in {str(self.rows_dir)!r} "
                f"({reason}); the chunks stored before it are kept: make the directory writable and run the "
                "same command with --resume"
            ) from None
        return path

    def identity(self) -> dict:
        """Which study and code this directory's chunks belong to (from ``study.json``; see :data:`CHUNK_META`)."""
        if self._identity is None:
            self._identity = _identity(self.read_spec())
        return self._identity

    _identity: dict | None = None

    def scan(self, phase: str) -> tuple[list, list]:
        """The chunks of a phase, checked: ``(good, bad)``, lists of ``(path, table)`` and ``(path, reason)``.

        A chunk is bad if it cannot be read (truncated, a flipped bit: its pages carry checksums), if it
        belongs to another study or was written by other code (its metadata, :data:`CHUNK_META`), if it
        is not the chunk its name says (a copy of another chunk), if its rows are not the runs it was
        written with, or if it repeats runs an earlier chunk (in name order) holds.
        """
        import pyarrow as pa
        import pyarrow.parquet as pq

        good: list = []
        bad: list = []
        mine = self.identity() if self.spec_path.exists() else None
        seen: dict = {}
        files = sorted(self.rows_dir.glob(f"{phase}-*.parquet")) if self.rows_dir.exists() else []
        for f in files:
            try:
                table = pq.ParquetFile(f, page_checksum_verification=True).read()
                table.validate(full=True)
            except (OSError, pa.ArrowException) as exc:
                why = " ".join(str(exc).split()) or type(exc).__name__
                bad.append((f, f"cannot be read ({why})"))
                continue
            raw = (table.schema.metadata or {}).get(CHUNK_META)
            if raw is not None:
                try:
                    meta = json.loads(raw)
                except ValueError:
                    meta = {}
                if mine is not None and meta.get("study") != mine["study"]:
                    bad.append(
                        (
                            f,
                            f"belongs to another study (spec digest {str(meta.get('study'))[:12]}, "
                            f"this study {mine['study'][:12]})",
                        )
                    )
                    continue
                if mine is not None and meta.get("code") != mine["code"]:
                    bad.append((f, "was written by another par4 or another version of a user's controller"))
                    continue
                if (meta.get("phase"), meta.get("key")) != (phase, f.stem[len(phase) + 1 :]):
                    bad.append((f, f"holds the rows of chunk {meta.get('phase')}-{meta.get('key')} (a copy)"))
                    continue
                if meta.get("runs") != table.num_rows or meta.get("rows") != _content_digest(table):
                    bad.append((f, "does not hold the rows it was written with"))
                    continue
            ids = _run_ids(table)
            if len(set(ids)) != len(ids):
                bad.append((f, "holds a run twice"))
                continue
            again = [seen[i] for i in ids if i in seen]
            if again:
                runs = "1 run" if len(again) == 1 else f"{len(again)} runs"
                where = again[0].name if len(set(again)) == 1 else f"other chunks hold ({_count_files(again)})"
                bad.append((f, f"repeats {runs} that {where}" + (" holds" if len(set(again)) == 1 else "")))
                continue
            seen.update(dict.fromkeys(ids, f))
            good.append((f, table))
        return good, bad

    def check(self, phases=None) -> None:
        """Refuse a directory with a bad chunk (:meth:`scan`): a ConfigError naming it and the remedy."""
        bad = [b for p in (phases or PHASES) for b in self.scan(p)[1]]
        if bad:
            raise ConfigError(self.bad_chunks_message(bad))

    def bad_chunks_message(self, bad: list) -> str:
        (f, why), more = bad[0], len(bad) - 1
        others = f" (and {more} more bad chunk{'s' if more > 1 else ''})" if more else ""
        return (
            f"study directory {str(self.dir)!r}: chunk {str(f)!r} {why}{others}; its runs cannot be trusted: "
            "run the study's command again with --resume, which sets bad chunks aside in "
            f"{str(self.dir / REJECTED)!r} and runs their samples again"
        )

    def set_aside(self, phase: str) -> list:
        """Move the bad chunks of a phase (:meth:`scan`) to ``DIR/rejected/``; returns ``(path, reason)`` of each."""
        _, bad = self.scan(phase)
        if bad:
            where = self.dir / REJECTED
            where.mkdir(exist_ok=True)
            for f, _ in bad:
                os.replace(f, _free_name(where / f.name))
        return bad

    def status_counts(self, phase: str) -> Counter:
        """How many stored runs of a phase ended in each status (only the status column is read)."""
        import pyarrow.parquet as pq

        counts: Counter = Counter()
        for f in sorted(self.rows_dir.glob(f"{phase}-*.parquet")) if self.rows_dir.exists() else []:
            # ParquetFile, not pq.read_table: that one imports pyarrow.dataset (0.25 s) on its first call
            counts.update(pq.ParquetFile(f).read(columns=["status"]).column("status").to_pylist())
        return counts

    def read_phase(self, phase: str):
        """The rows of one phase as a DataFrame (empty if none); a bad chunk (:meth:`scan`) is a ConfigError."""
        import pandas as pd

        good, bad = self.scan(phase)
        if bad:
            raise ConfigError(self.bad_chunks_message(bad))
        frames = [t.to_pandas() for _, t in good]
        frames = [f for f in frames if len(f)]
        if not frames:
            return pd.DataFrame()
        return pd.concat(frames, ignore_index=True)


#: The key of a chunk's Parquet metadata: JSON of the study it belongs to (``study``: the spec's growth
#: digest; ``code``: par4's version and the users' controllers' code), its ``phase`` and ``key``, and the
#: rows it holds (``runs``, how many; ``rows``, a digest of their columns and values).
CHUNK_META = b"par4.chunk"
#: Where ``--resume`` moves the chunks it cannot trust (``DIR/rejected/``).
REJECTED = "rejected"
_ID_COLUMNS = ("phase", "trial", "cell", "sample_id", "controller")


def _identity(stored: dict) -> dict:
    import hashlib

    code = {"par4": stored.get("par4_version"), "user_code": stored.get("user_code")}
    return {
        "study": stored.get("growth_digest") or stored.get("digest"),
        "code": hashlib.sha256(json.dumps(code, sort_keys=True).encode()).hexdigest(),
    }


def _run_ids(table) -> list:
    cols = [table.column(c).to_pylist() if c in table.column_names else [None] * table.num_rows for c in _ID_COLUMNS]
    return list(zip(*cols))


def _content_digest(table) -> str:
    """SHA-256 of a table's column names, types and values (nulls included): what a chunk holds, whatever the
    layout of its buffers."""
    import hashlib

    import numpy as np
    import pyarrow as pa
    import pyarrow.compute as pc

    h = hashlib.sha256()
    for name, col in zip(table.column_names, table.columns):
        h.update(json.dumps([name, str(col.type)]).encode())
        h.update(np.asarray(pc.is_null(col).to_numpy(zero_copy_only=False), dtype=bool).tobytes())
        if pa.types.is_integer(col.type) or pa.types.is_floating(col.type) or pa.types.is_boolean(col.type):
            filled = col.fill_null(False if pa.types.is_boolean(col.type) else 0)
            h.update(np.ascontiguousarray(filled.to_numpy(zero_copy_only=False)).tobytes())
        else:
            h.update(json.dumps(col.to_pylist(), default=repr).encode())
    return h.hexdigest()


def _count_files(paths: list) -> str:
    """How many of ``paths`` lie in each file: "1 in a.parquet, 2 in b.parquet"."""
    return ", ".join(f"{n} in {f.name}" for f, n in Counter(paths).items())


def _free_name(path: Path) -> Path:
    n, p = 1, path
    while p.exists():
        p, n = path.with_name(f"{path.stem}.{n}{path.suffix}"), n + 1
    return p


def _library_versions(tune: bool) -> dict:
    """The versions of the libraries a study's numbers depend on (optuna's sampler too, for a tuning study)."""
    from importlib.metadata import PackageNotFoundError, version

    out: dict[str, str | None] = {}
    for name in ("numpy", "numba", "scipy", *(("optuna",) if tune else ())):
        try:
            out[name] = version(name)
        except PackageNotFoundError:  # pragma: no cover - a dependency par4 installs
            out[name] = None
    return out


def _check_same_code(directory: Path, stored: dict, spec) -> None:
    """Refuse to resume a study with another par4, or with a user's controller whose module changed."""
    from par4 import __version__

    if stored.get("par4_version", __version__) != __version__:
        raise ConfigError(
            f"--resume {str(directory)!r}: the study's runs were made by par4 {stored['par4_version']}, this is "
            f"par4 {__version__}; its rows could differ from theirs: resume with par4 {stored['par4_version']}, "
            "or start a new study"
        )
    before = stored.get("user_code")
    if before is None:  # a study stored before par4 recorded its users' code
        return
    now = spec.user_code()
    for name in sorted(set(before) | set(now)):
        if before.get(name) != now.get(name):
            raise ConfigError(
                f"--resume {str(directory)!r}: the module of controller {name!r} changed since the study's runs "
                "were stored; resumed, its rows would mix two laws: restore the module, or start a new study"
            )


def _column(values: list):
    """One Parquet column: typed from its values, NaN and None as nulls (as pandas' writer stored them).

    The type comes first, from the values as they are (a column of NaN only,
    a chunk of refused runs, stays double rather than becoming pyarrow's
    null type, which other chunks' doubles cannot be read together with);
    then NaN becomes null in float columns.  A column pyarrow cannot type (a
    string beside a NaN) is typed with NaN as null from the start.
    """
    import pyarrow as pa

    try:
        a = pa.array(values)
    except (pa.ArrowInvalid, pa.ArrowTypeError):
        return pa.array(values, from_pandas=True)
    if pa.types.is_floating(a.type):
        a = pa.array(values, type=a.type, from_pandas=True)
    return a


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def load(directory: str | Path):
    """A study's rows as a pandas DataFrame, in a fixed order whatever the order the runs finished in.

    Parameters
    ----------
    directory : str or Path
        A study's output directory (``par4 study run ... --out DIR``).

    Returns
    -------
    pandas.DataFrame
        One row per run: ``phase`` (ensemble, grid, tune or evaluate),
        ``cell`` (grid cell), ``sample_id``, ``controller``, ``trial``
        (tuning), the inputs (one column per grid axis, distribution key and
        tuned gain), ``status``, ``message``, ``samples`` and the metrics.
        Sorted by phase, trial, cell, sample id and the spec's controller order.
    """
    import pandas as pd

    store = StudyStore(directory)
    if not store.exists():
        raise ConfigError(f"study directory {str(directory)!r}: no study.json there (not a study's --out)")
    spec = store.read_spec()["spec"]
    order = {c: i for i, c in enumerate(spec["study"]["controllers"])}
    frames = [store.read_phase(p) for p in PHASES]
    frames = [f for f in frames if len(f)]
    if not frames:
        return pd.DataFrame(columns=["phase", "cell", "sample_id", "controller", "status", "message"])
    df = pd.concat(frames, ignore_index=True)
    df["_p"] = df["phase"].map({p: i for i, p in enumerate(PHASES)})
    df["_c"] = df["controller"].map(order).fillna(len(order))
    if "trial" not in df:
        df["trial"] = -1
    df["trial"] = df["trial"].fillna(-1).astype("int64")
    df = df.sort_values(["_p", "trial", "cell", "sample_id", "_c"], kind="stable").drop(columns=["_p", "_c"])
    return df.reset_index(drop=True)
