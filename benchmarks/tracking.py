"""A run's numbers logged to MLflow or TensorBoard as it trains (`--track`, off by default; the
`track` extra).

- MLflow: one MLflow run per run folder (variant x seed), with the `RunConfig` as parameters
  (dotted keys), each epoch's metrics (train and validation loss, learning rate, gradient
  norm, each MAT site's realised perturbation, absolute and relative to r) and the final SR
  and PWSR. Without a tracking URI, a local store under the output folder, `OUT/mlflow.db`
  (`mlflow ui --backend-store-uri sqlite:///OUT/mlflow.db`): MLflow 3 refuses new file stores.
  SQLite suits one machine; a cluster's runs want an MLflow server (`--track-uri`). A resumed
  run goes on in the same MLflow run: its id is kept in `RUN/tracking.json`.
- TensorBoard: event files in `RUN/tensorboard/` (`tensorboard --logdir OUT`).

MLflow 3 sends usage telemetry unless told not to: `QUIET` is set before it is imported.
"""

from __future__ import annotations

import json
import logging
import os
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from encoders.shared.atomic import atomic_write_json

TRACKERS = ("mlflow", "tensorboard")
EXTRA = "dialmat[track]"
QUIET = {"MLFLOW_DISABLE_TELEMETRY": "true", "DO_NOT_TRACK": "true"}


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
        """Before any work: the library this tracker needs, or an error naming the extra."""
        _needs("mlflow" if self.kind == "mlflow" else "tensorboard")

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
    run's) gets no MLflow run, and a restarted run a new one."""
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

    def close(self) -> None:
        if self._tracker is not None:
            self._tracker.close()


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
    tracker.epochs(json.loads(history.read_text())["history"])


def _needs(module: str):
    try:
        return __import__(module, fromlist=["_"])
    except ImportError:
        message = f"--track needs {module}, which is not installed: pip install '{EXTRA}'"
        raise ValueError(message) from None


def _mlflow_client(uri: str | None):
    """An MLflow client of `uri`, MLflow's telemetry off (`QUIET`, read when it is imported),
    without the deprecation warning that its SQLite store gives on every start (about
    SQLAlchemy's API, not ours) or its INFO lines about making its tables."""
    os.environ.update(QUIET)
    logging.getLogger("mlflow.store.db.utils").setLevel(logging.WARNING)
    warnings.filterwarnings("ignore", message="The ``noload`` loader strategy is deprecated")
    return _needs("mlflow").MlflowClient(tracking_uri=uri)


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
        saved = json.loads(self.record.read_text()) if self.record.exists() else {}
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
        self.client.set_terminated(self.run_id)

    def close(self) -> None:
        pass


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

    def close(self) -> None:
        self.writer.close()
