"""A run's numbers logged to MLflow or TensorBoard as it trains (`--track`, off by default; the
`track` extra).

- MLflow: one MLflow run per run folder (variant x seed), with the `RunConfig` as parameters
  (dotted keys), each epoch's metrics (train and validation loss, learning rate, gradient
  norm, each MAT site's realised perturbation, absolute and relative to r) and the final SR
  and PWSR. Without a tracking URI, a local store under the output folder, `OUT/mlflow.db`
  (`mlflow ui --backend-store-uri sqlite:///OUT/mlflow.db`): MLflow 3 refuses new file stores.
  SQLite suits one machine; a cluster's runs want an MLflow server (`--track-uri`). A resumed
  run goes on in the same MLflow run: its id is kept in `RUN/tracking.json`. A given store is
  checked before any work (`check_store`), and each MLflow run ends FINISHED, FAILED or KILLED
  as its run did (`open_tracker` in a `with` block).
- TensorBoard: event files in `RUN/tensorboard/` (`tensorboard --logdir OUT`).

MLflow 3 sends usage telemetry unless told not to: `QUIET` is set before it is imported.
"""

from __future__ import annotations

import importlib.util
import json
import logging
import os
import sqlite3
import tempfile
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import quote, urlsplit

from mat.shared.atomic import atomic_write_json, read_json

TRACKERS = ("mlflow", "tensorboard")
EXTRA = "dialmat[track]"
QUIET = {"MLFLOW_DISABLE_TELEMETRY": "true", "DO_NOT_TRACK": "true"}
STORES = "sqlite:///PATH (a SQLite file, made if missing) or http(s)://HOST:PORT (an MLflow server)"
# How long the check waits for a store: a server that has not answered by then is down or hung
# (MLflow's own client would retry for minutes; a live server's first answer took 3 s on a busy
# 2-core machine), and a SQLite store this busy is being written.
PROBE_S = 10


@dataclass(frozen=True)
class Tracking:
    """What to log a run to: `kind` one of `TRACKERS`; `uri` MLflow's tracking URI."""

    kind: str
    uri: str | None = None
    experiment: str = "dialmat"

    def __post_init__(self) -> None:
        if self.kind not in TRACKERS:
            raise ValueError(f"unknown tracker {self.kind!r}; valid: {', '.join(TRACKERS)}")

    def check(self) -> None:
        """Before any work: the library this tracker needs (or an error naming the extra), and
        the MLflow store of `uri`, if given, answering and taking a write (`check_store`)."""
        module = "mlflow" if self.kind == "mlflow" else "tensorboard"
        if importlib.util.find_spec(module) is None:  # not imported here: MLflow takes seconds
            raise _missing(module)
        if self.kind == "mlflow" and self.uri is not None:
            check_store(self.uri)

    def under(self, out: str | Path) -> Tracking:
        """The same, with MLflow's default store made `out/mlflow.db`."""
        if self.kind != "mlflow" or self.uri:
            return self
        store = Path(out).resolve() / "mlflow.db"
        return Tracking(self.kind, f"sqlite:///{store}", self.experiment)

    def prepare(self) -> None:
        """Make MLflow's store and experiment now: by one process (an ablation's), not by its
        first runs in a race."""
        if self.kind == "mlflow":
            _experiment_id(_mlflow_client(self.uri), self.experiment)


def check_store(uri: str) -> None:
    """Refuse, in one line naming `uri`, a tracking URI that MLflow could not log to: a form
    this does not support (MLflow 3 makes no file stores), an MLflow server that does not answer
    within `PROBE_S` seconds, or a SQLite store (or the folder it would be made in) that cannot
    be written. Unchecked, MLflow found out once the run had trained, after minutes of retries.

    >>> check_store("nonsense://foo")
    Traceback (most recent call last):
    ...
    ValueError: --track-uri nonsense://foo: not a store dialmat logs to; valid: sqlite:///PATH ...
    """
    scheme = urlsplit(uri).scheme.split("+")[0]  # sqlite+pysqlite: SQLAlchemy's driver names
    if scheme == "sqlite":
        problem = _sqlite_problem(uri)
    elif scheme in ("http", "https"):
        problem = _server_problem(uri)
    elif scheme in ("", "file"):
        path = Path(urlsplit(uri).path if scheme else uri).absolute()
        store = path / "mlflow.db" if path.is_dir() else path
        problem = (
            f"a path: MLflow 3 makes no file stores; for a SQLite store there, "
            f"sqlite:///{store}; valid: {STORES}"
        )
    else:
        problem = f"not a store dialmat logs to; valid: {STORES}"
    if problem:
        raise ValueError(f"--track-uri {uri}: {problem}")


def _sqlite_problem(uri: str) -> str | None:
    """What keeps MLflow from writing the SQLite store of `uri`, or None: MLflow makes a missing
    file (and its folders), so then the nearest folder that exists must take a file."""
    _, slashes, rest = uri.partition(":///")
    path = rest.split("?")[0]
    if not slashes or path in ("", ":memory:"):  # in memory: gone with the process
        return "names no file; valid: sqlite:///PATH (relative), sqlite:////PATH (absolute)"
    path = Path(path)
    if path.is_dir():
        return f"{path} is a folder; name a file in it: sqlite:///{path.absolute() / 'mlflow.db'}"
    if path.exists():
        return _sqlite_write_problem(path)
    folder = next(p for p in path.absolute().parents if p.exists())
    try:
        tempfile.TemporaryFile(dir=folder).close()
    except OSError as exc:
        return (
            f"{folder}, where MLflow would make the store, cannot be written ({exc.strerror}); "
            "name a folder you may write"
        )
    return None


def _sqlite_write_problem(path: Path) -> str | None:
    """A write to the SQLite file `path`, undone: what refused it, or None. A read-only file,
    or a folder that cannot take its journal, refuses at once, where MLflow retried for 110 s."""
    try:
        db = sqlite3.connect(
            f"file:{quote(str(path))}?mode=rw", uri=True, timeout=PROBE_S, isolation_level=None
        )
        try:
            db.execute("BEGIN IMMEDIATE")  # a writer's lock: another's is waited for
            db.execute("CREATE TABLE dialmat_write_probe (x)")  # a page and the journal written
            db.execute("ROLLBACK")
        finally:
            db.close()
    except sqlite3.OperationalError as exc:
        if "locked" in str(exc):  # another process writes it now: so it can be written
            return None
        return (
            f"{path} cannot be written ({exc}); a SQLite store must be a file you may write, in "
            "a folder you may write (its journal goes beside it)"
        )
    except sqlite3.DatabaseError as exc:
        return f"{path} is not a SQLite database ({exc}); name an MLflow store, or a new file"
    return None


def _server_problem(uri: str) -> str | None:
    """What keeps the MLflow server of `uri` from taking our runs, or None: one request to its
    API through MLflow's own client (its credentials, its TLS settings), not retried, and given
    `PROBE_S` seconds to connect and as many to answer."""
    _mlflow()
    from mlflow.utils.credentials import get_default_host_creds
    from mlflow.utils.rest_utils import http_request

    endpoint = "/api/2.0/mlflow/experiments/get-by-name"
    try:
        response = http_request(
            get_default_host_creds(uri),
            endpoint,
            "GET",
            max_retries=0,
            retry_codes=(),  # a 503 is an answer, to report, not a reason to wait
            timeout=PROBE_S,
            params={"experiment_name": "dialmat"},
        )
    except Exception as exc:  # MLflow's words for what requests raised
        why = _unreachable(exc)
        return f"no MLflow server answers ({why}); start one (mlflow server), or name yours"
    code = response.status_code
    if code in (401, 403):
        return (
            f"the server refuses us (HTTP {code}); give MLflow its credentials "
            "(MLFLOW_TRACKING_USERNAME and MLFLOW_TRACKING_PASSWORD, or MLFLOW_TRACKING_TOKEN)"
        )
    if code != 200 and not (code == 404 and "RESOURCE_DOES_NOT_EXIST" in response.text):
        return (
            f"answers, but not as an MLflow server (HTTP {code} from {endpoint}); valid: {STORES}"
        )
    return None


def _unreachable(exc: Exception) -> str:
    """Why MLflow's request to a server failed, in words: requests' error is the context of
    MLflow's, and urllib3's the reason of that (a read timeout, not retried, comes as a
    ConnectionError whose reason says so; a refused connection's reason is a kind of timeout)."""
    import requests
    from urllib3.exceptions import NewConnectionError
    from urllib3.exceptions import TimeoutError as Urllib3Timeout

    cause = exc.__context__
    reason = getattr(cause.args[0], "reason", None) if cause and cause.args else None
    if isinstance(cause, requests.exceptions.SSLError):
        return "its TLS handshake failed"
    waited = isinstance(reason, Urllib3Timeout) and not isinstance(reason, NewConnectionError)
    if isinstance(cause, requests.Timeout) or waited:
        return f"no answer within {PROBE_S} s"
    if isinstance(cause, requests.ConnectionError):
        return "cannot connect: nothing listens at that host and port, or no such host"
    return " ".join(str(exc).split())


def flatten(data: Any, prefix: str = "") -> dict[str, str]:
    """A nested config as dotted keys and string values (MLflow's parameters).

    >>> flatten({"policy": {"mat": {"eps": 0.3}, "answers": "pooled"}, "seed": 0})
    {'policy.mat.eps': '0.3', 'policy.answers': 'pooled', 'seed': '0'}
    """
    if isinstance(data, dict):
        out: dict[str, str] = {}
        for key, value in data.items():
            out.update(flatten(value, f"{prefix}{key}."))
        return out
    return {prefix.rstrip("."): json.dumps(data) if isinstance(data, list) else str(data)}


def epoch_metrics(row: dict[str, Any]) -> dict[str, float]:
    """An epoch's history row as metric names and values."""
    metrics = {k: row[k] for k in ("train_loss", "val_loss", "lr", "grad_norm") if k in row}
    for key in ("delta_norm", "delta_norm_relative"):
        metrics.update({f"{key}/{site}": v for site, v in row.get(key, {}).items()})
    return {k: float(v) for k, v in metrics.items()}


def open_tracker(tracking: Tracking, folder: str | Path, config):
    """The tracker of the run of `config` (a `RunConfig`) in `folder`: an MLflow run named
    variant-s<seed> with the whole config as parameters, or the folder's event files. It opens
    at its first use, when the run has claimed its folder: a folder the run refuses (another
    run's) gets no MLflow run, and a restarted run a new one. Hold it in a `with` block, whose
    end is the MLflow run's: FINISHED, or FAILED if the block raised, or KILLED if it was
    stopped (Ctrl-C; a launcher's SIGTERM, which a worker turns into SystemExit).

        with open_tracker(tracking, folder, config) as tracker:
            train(..., on_epoch=tracker.epochs)
    """
    if tracking.kind == "mlflow":
        from policies.overrides import to_data  # torch: only once a run is tracked

        name, params = f"{config.variant}-s{config.seed}", to_data(config)
        return _Deferred(lambda: MlflowTracker(tracking, Path(folder), name, params))
    return _Deferred(lambda: TensorboardTracker(Path(folder)))


class _Deferred:
    """A tracker made at its first use."""

    def __init__(self, make):
        self._make, self._tracker = make, None

    def _opened(self):
        if self._tracker is None:
            self._tracker = self._make()
        return self._tracker

    def epochs(self, history: list[dict[str, Any]]) -> None:
        self._opened().epochs(history)

    def final(self, summary: dict[str, Any]) -> None:
        self._opened().final(summary)

    def close(self, status: str = "FINISHED") -> None:
        if self._tracker is not None:
            self._tracker.close(status)

    def __enter__(self) -> _Deferred:
        return self

    def __exit__(self, error: type[BaseException] | None, value, traceback) -> None:
        try:
            self.close(_status(error))
        except Exception:
            if error is None:
                raise
            # else the run's own error is the one to see, not its tracker's on the way out


def _status(error: type[BaseException] | None) -> str:
    """MLflow's end state of a run that ended by `error` (None: it did not raise)."""
    if error is None:
        return "FINISHED"
    return "KILLED" if issubclass(error, (KeyboardInterrupt, SystemExit)) else "FAILED"


FINAL = ("sr", "pwsr", "heldout_acc", "seen_acc")  # a run's headline numbers, of either kind


def final_metrics(summary: dict[str, Any]) -> dict[str, float]:
    """What a finished run logs: its kind's headline numbers (SR and PWSR; held-out and seen
    accuracy), then its robust accuracy at each radius where measured, as rob_at_R (MLflow's
    names cannot hold an @).

    >>> final_metrics({"sr": 0.5, "pwsr": 0.25, "episodes": 9, "rob@0.01": 0.75})
    {'sr': 0.5, 'pwsr': 0.25, 'rob_at_0.01': 0.75}
    """
    keys = [k for k in FINAL if k in summary] + [k for k in summary if k.startswith("rob")]
    return {k.replace("@", "_at_"): float(summary[k]) for k in keys}


def catch_up(tracker, folder: str | Path) -> None:
    """After training: every epoch of the run's history.json that `tracker` has not logged,
    such as those of a stage that a killed run finished before it could log them."""
    history = Path(folder) / "performer" / "history.json"
    fix = f"remove {folder} and run the command again, which trains that run anew"
    tracker.epochs(read_json(history, f"{fix} (dialmat train: or add --restart)")["history"])


def _needs(module: str):
    try:
        return __import__(module, fromlist=["_"])
    except ImportError:
        raise _missing(module) from None


def _missing(module: str) -> ValueError:
    return ValueError(f"--track needs {module}, which is not installed: pip install '{EXTRA}'")


def _mlflow():
    """MLflow, its telemetry off (`QUIET`, read when it is imported), without the deprecation
    warning that its SQLite store gives on every start (about SQLAlchemy's API, not ours) or its
    INFO lines about making its tables."""
    os.environ.update(QUIET)
    logging.getLogger("mlflow.store.db.utils").setLevel(logging.WARNING)
    warnings.filterwarnings("ignore", message="The ``noload`` loader strategy is deprecated")
    return _needs("mlflow")


def _mlflow_client(uri: str | None):
    return _mlflow().MlflowClient(tracking_uri=uri)


def _experiment_id(client, name: str) -> str:
    """The id of MLflow's experiment `name`; made if missing (two workers may race to make
    it)."""
    for _ in range(2):
        found = client.get_experiment_by_name(name)
        if found is not None:
            return found.experiment_id
        try:
            return client.create_experiment(name)
        except Exception:  # another worker made it first: look it up again
            continue
    raise RuntimeError(f"MLflow experiment {name!r} could not be made or found")


class MlflowTracker:
    def __init__(self, tracking: Tracking, folder: Path, name: str, params: dict[str, Any]):
        self.client = _mlflow_client(tracking.uri)
        self._entities = _needs("mlflow.entities")
        self.record = folder / "tracking.json"
        fix = "remove it: the run then logs to a new MLflow run"
        saved = read_json(self.record, fix) if self.record.exists() else {}
        if saved.get("mlflow_uri") == tracking.uri and saved.get("mlflow_run_id"):
            self.run_id, self.uri = saved["mlflow_run_id"], tracking.uri  # goes on where it was
            self.logged = saved.get("logged_epochs", 0)
            self.client.update_run(self.run_id, status="RUNNING")
            return
        experiment = _experiment_id(self.client, tracking.experiment)
        self.run_id = self.client.create_run(experiment, run_name=name).info.run_id
        self.uri, self.logged = tracking.uri, 0
        Param = self._entities.Param
        self.client.log_batch(self.run_id, params=[Param(k, v) for k, v in flatten(params).items()])
        self._save()

    def _save(self) -> None:
        atomic_write_json(
            self.record,
            {"mlflow_uri": self.uri, "mlflow_run_id": self.run_id, "logged_epochs": self.logged},
        )

    def epochs(self, history: list[dict[str, Any]]) -> None:
        """The epochs of `history` not logged yet (a resumed run's are logged once)."""
        stamp = int(time.time() * 1000)
        Metric = self._entities.Metric
        for row in history[self.logged :]:
            metrics = [Metric(k, v, stamp, row["epoch"]) for k, v in epoch_metrics(row).items()]
            self.client.log_batch(self.run_id, metrics=metrics)
            self.logged += 1
            self._save()

    def final(self, summary: dict[str, Any]) -> None:
        stamp = int(time.time() * 1000)
        Metric = self._entities.Metric
        metrics = [Metric(k, v, stamp, 0) for k, v in final_metrics(summary).items()]
        self.client.log_batch(self.run_id, metrics=metrics)

    def close(self, status: str = "FINISHED") -> None:
        """The MLflow run's end: FINISHED, FAILED or KILLED (resumed, it is RUNNING again)."""
        self.client.set_terminated(self.run_id, status)


class TensorboardTracker:
    def __init__(self, folder: Path):
        _needs("tensorboard")
        from torch.utils.tensorboard import SummaryWriter

        self.writer = SummaryWriter(log_dir=str(folder / "tensorboard"))
        self.logged = 0

    def epochs(self, history: list[dict[str, Any]]) -> None:
        """The epochs of `history` not written yet (by this writer: a resumed run writes a new
        event file, and TensorBoard reads a step's last value)."""
        for row in history[self.logged :]:
            for key, value in epoch_metrics(row).items():
                self.writer.add_scalar(key, value, row["epoch"])
            self.logged += 1
        self.writer.flush()

    def final(self, summary: dict[str, Any]) -> None:
        for key, value in final_metrics(summary).items():
            self.writer.add_scalar(f"eval/{key}", value, 0)
        self.writer.flush()

    def close(self, status: str = "FINISHED") -> None:  # TensorBoard has no run status
        self.writer.close()
