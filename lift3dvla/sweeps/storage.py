"""Optuna storages for sweeps: the default SQLite file, PostgreSQL for many machines, a claim lock so
two workers never take the same grid point, and the study check against the sweep definition."""

from __future__ import annotations

import contextlib
import fcntl
import threading
import time
import warnings
import zlib
from pathlib import Path
from typing import Iterator

import optuna
import sqlalchemy

from lift3dvla.errors import first_line
from lift3dvla.sweeps.spec import Sweep, SweepError, merged_reasons

DEFAULT_RUNS = Path("runs/sweeps")
_THREAD_LOCK = threading.Lock()


def default_storage(runs_dir: Path = DEFAULT_RUNS) -> str:
    return f"sqlite:///{runs_dir / 'optuna.db'}"


def redact(url: str) -> str:
    """The URL with its password hidden, for messages."""
    return sqlalchemy.engine.make_url(url).render_as_string(hide_password=True)


def normalize_url(url: str) -> str:
    """``postgresql://`` -> ``postgresql+psycopg://``: the driver we install (psycopg 3), whichever
    default the installed SQLAlchemy has."""
    try:
        parsed = sqlalchemy.engine.make_url(url)
    except sqlalchemy.exc.ArgumentError:
        raise SweepError(f"--storage {url!r} is not a database URL; use sqlite:///path/optuna.db or "
                         "postgresql://user:password@host:5432/dbname") from None
    if parsed.get_backend_name() not in ("sqlite", "postgresql"):
        raise SweepError(f"--storage {parsed.render_as_string(hide_password=True)!r}: {parsed.get_backend_name()!r} "
                         "is not a storage we support; use sqlite:///path/optuna.db or postgresql://user:password@host:5432/dbname")
    if parsed.drivername == "postgresql":
        parsed = parsed.set(drivername="postgresql+psycopg")
    return parsed.render_as_string(hide_password=False)


def open_storage(url: str, heartbeat: int = 30, create: bool = True) -> optuna.storages.RDBStorage:
    """An RDBStorage whose running trials beat every ``heartbeat`` s (stale after 3 beats missed);
    fails at once, naming the URL (password hidden), when the database cannot be reached.
    ``storage.url`` is the normalised URL, the one trial subprocesses get. ``create=False`` (readers
    such as sweep-report) refuses an SQLite file that does not exist instead of creating it."""
    url = normalize_url(url)
    parsed = sqlalchemy.engine.make_url(url)
    backend = parsed.get_backend_name()
    if backend not in ("sqlite", "postgresql"):
        raise SweepError(f"--storage {redact(url)}: only sqlite:/// (one machine) and postgresql:// (many) are supported")
    if backend == "sqlite":
        if not parsed.database or parsed.database == ":memory:":
            raise SweepError(f"--storage {url!r}: an SQLite storage needs a file, e.g. sqlite:///runs/sweeps/optuna.db")
        if not create and not Path(parsed.database).is_file():
            raise SweepError(f"--storage {url}: no such database file (lift3dvla sweep creates it); nothing was created")
        Path(parsed.database).parent.mkdir(parents=True, exist_ok=True)
        engine_kwargs = {"connect_args": {"timeout": 60}}
    else:
        engine_kwargs = {"pool_pre_ping": True, "connect_args": {"connect_timeout": 10}}
    warnings.filterwarnings("ignore", category=optuna.exceptions.ExperimentalWarning)  # heartbeats, stable in use
    if backend == "postgresql":  # a server that is not there fails at once, not after the retries below
        try:
            with sqlalchemy.create_engine(url, **engine_kwargs).connect():
                pass
        except (sqlalchemy.exc.SQLAlchemyError, ImportError) as error:
            raise _unreachable(url, error) from None
    for attempt in range(3):
        try:
            return optuna.storages.RDBStorage(url, engine_kwargs=engine_kwargs, heartbeat_interval=heartbeat,
                                              grace_period=3 * heartbeat)
        except sqlalchemy.exc.SQLAlchemyError as error:
            # Workers started together on a fresh database race to create Optuna's tables; the loser retries.
            failure = error
            time.sleep(0.5 + attempt)
        except ImportError as error:
            failure = error
            break
    raise _unreachable(url, failure)


def _unreachable(url: str, error: Exception) -> SweepError:
    return SweepError(f"cannot reach the storage {redact(url)}: {first_line(getattr(error, 'orig', None) or error)}")


@contextlib.contextmanager
def claim_lock(storage: optuna.storages.RDBStorage, study: str) -> Iterator[None]:
    """Mutual exclusion between every worker of ``study``, on this machine or any other: a file lock
    beside an SQLite database, a PostgreSQL advisory lock otherwise. Claims are read-check-create
    sequences, which Optuna's storage alone does not make atomic."""
    with _THREAD_LOCK:
        if storage.engine.name == "sqlite":
            with open(f"{storage.engine.url.database}.lock", "a") as handle:
                fcntl.flock(handle, fcntl.LOCK_EX)
                try:
                    yield
                finally:
                    fcntl.flock(handle, fcntl.LOCK_UN)
            return
        key = zlib.crc32(f"lift3dvla-sweep:{study}".encode())
        with storage.engine.connect() as connection:
            connection.execute(sqlalchemy.text("SELECT pg_advisory_lock(:key)"), {"key": key})
            try:
                yield
            finally:
                connection.execute(sqlalchemy.text("SELECT pg_advisory_unlock(:key)"), {"key": key})


def build_pruner(spec: dict | None) -> optuna.pruners.BasePruner:
    """``{class: MedianPruner, n_startup_trials: 5}`` -> optuna.pruners.MedianPruner(n_startup_trials=5)."""
    if not spec:
        return optuna.pruners.NopPruner()
    kwargs = {k: v for k, v in spec.items() if k != "class"}
    cls = getattr(optuna.pruners, spec["class"], None)
    if not isinstance(cls, type) or not issubclass(cls, optuna.pruners.BasePruner):
        names = [n for n in dir(optuna.pruners) if n.endswith("Pruner") and n != "BasePruner"]
        raise SweepError(f"pruner.class {spec['class']!r} is not an Optuna pruner; allowed: {', '.join(names)}")
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as error:
        raise SweepError(f"pruner {spec}: {error}") from None


def build_sampler(sweep: Sweep) -> optuna.samplers.BaseSampler:
    if sweep.sampler["name"] == "grid":
        grid = {p.name: p.grid for p in sweep.space}
        return optuna.samplers.GridSampler({**grid, "seed": list(sweep.seeds)}, seed=0)
    options = {k: v for k, v in sweep.sampler.items() if k in ("seed", "n_startup_trials")}
    return optuna.samplers.TPESampler(**options)


def open_study(sweep: Sweep, storage: optuna.storages.RDBStorage) -> optuna.Study:
    """Create the sweep's study, or load it and refuse one made from a different definition."""
    definition = sweep.definition()
    with claim_lock(storage, sweep.study):
        study = optuna.create_study(study_name=sweep.study, storage=storage, sampler=build_sampler(sweep),
                                    pruner=build_pruner(sweep.pruner), direction=sweep.direction, load_if_exists=True)
        stored = study.user_attrs.get("definition")
        if stored is None:
            study.set_user_attr("definition", definition)
        elif stored != definition:
            fields = sorted(k for k in set(stored) | set(definition) if stored.get(k) != definition.get(k))
            raise SweepError(
                f"study {sweep.study!r} in {redact(storage.url)} was created from a different sweep definition "
                f"(differs in: {', '.join(fields)}); name another study (--study NAME or `study:` in the file) "
                f"or delete it: optuna delete-study --study-name {sweep.study} --storage {redact(storage.url)}")
        # Report metadata may be edited between runs; a confirmation's chosen points add up over its runs.
        chosen = merged_reasons(study.user_attrs.get("chosen", {}), sweep.chosen)
        for key, value in {"paper": sweep.paper, "plot": sweep.plot, "description": sweep.description,
                           "sweep_file": sweep.path, "space": [p.name for p in sweep.space], "level": sweep.level,
                           "screening_study": sweep.screening_study, "chosen": chosen}.items():
            study.set_user_attr(key, value)
    return study
