"""An embodied run's checks before any work: its encoders, data, environment, MAT sites and
evaluation split, each failing in one line before anything is written; and its data prepared.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import torch

from benchmarks.config import RunConfig, default_data
from benchmarks.kinds.embodied.folder import RunFolderError
from benchmarks.tasks.base import Task, TaskUnsupportedError
from benchmarks.tasks.dataset import read_manifest, require_split
from encoders.perturbations import get_method
from policies.data import Vocab
from policies.features import Featurizer
from policies.policy import Performer
from policies.train import make_mat


def check_encoders(configs: Iterable[RunConfig]) -> None:
    """Build every encoder the runs need, so that an unknown encoder, a bad option or missing
    pretrained weights fail now, naming the encoder (and where weights were looked for), not
    after the data, or after run.json or ablate.json were written."""
    seen = set()
    for config in configs:
        policy = config.policy
        key = (policy.text, policy.image, policy.encoders, policy.encoder_options)
        if key not in seen:
            seen.add(key)
            Featurizer(policy, Vocab(("<pad>", "<unk>")))


def check_data(config: RunConfig, task: Task) -> None:
    """The run's dataset is usable, before anything is written. The preset's own folder (no
    `--data`) is generated when missing; a folder the user named must hold a dataset, finished
    (one made by `dialmat data --set ...` is used as it is: its manifest says what it is)."""
    data = Path(config.data)
    if generates(config, task):
        return
    if not data.is_dir():
        made = f"; make one with dialmat data --out {data}" if task.presets else ""
        raise RunFolderError(
            f"--data {data} is not a folder of task {config.task.name!r}'s data: pass the folder "
            f"that holds it{made}, or omit --data to use the preset's dataset"
        )
    manifest = read_manifest(data)
    if manifest is not None and not manifest.get("complete"):
        raise RunFolderError(
            f"--data {data}: its generation did not finish; run the dialmat data command that "
            "made it again to complete it"
        )


def check_online(config: RunConfig, task: Task) -> None:
    """The Questioner's RL steps the task's environment: a task without one here fails now,
    not after the performer has trained."""
    if config.questioner.rl_episodes > 0:
        try:
            task.make_env()
        except TaskUnsupportedError as exc:
            raise ValueError(
                f"training the Questioner steps the environment, and {exc}; or set "
                "questioner.rl_episodes=0 to train it by imitation alone"
            ) from None


def check_mat(performer: Performer, seed: int) -> None:
    """Build the run's MAT sites on its performer once and remove them: a method that cannot
    be built (a plugin's, say) fails before anything is written. The global RNG is left as it
    was, so that training is what it would have been."""
    method = performer.spec.config.mat.method
    with torch.random.fork_rng(devices=[]):
        try:
            sites, _ = make_mat(performer.model, performer.spec, seed=seed)
        except (ValueError, KeyError):  # our own checks' errors, already worded
            raise
        except Exception as exc:  # a plugin's factory: any error, named as the method's
            source = get_method(method).source
            raise ValueError(
                f"policy.mat.method {method!r} (from {source}) could not be built on this "
                f"run's model: {type(exc).__name__}: {exc}"
            ) from None
        for site in sites.values():
            site.remove()


def check_split(config: RunConfig, split: str) -> None:
    """An evaluation split the run's dataset has (or, not generated yet, will have)."""
    require_split(config.data, split)


def generates(config: RunConfig, task: Task) -> bool:
    """Whether the run's data is the preset's, in its default folder, generated when missing
    (a folder named with --data is the user's, read as it is)."""
    return bool(task.presets) and Path(config.data) == default_data(config.task)


def prepare_data(config: RunConfig, task: Task, progress: bool) -> None:
    """Generate the preset's dataset (resuming; nothing to do when it is complete)."""
    if generates(config, task):
        task.generate(config.task.preset, config.data, progress=progress)
