"""The embodied kind: an arm is a policy variant; a run trains the performer and the Questioner
of one variant x seed (`train`), then evaluates episodes online on the simulator (`evaluate`).
Its run folder is `folder`'s, and `preflight` checks a run before any work.

Its units are subgoal episodes, its metrics SR and PWSR, and robust accuracy is measured on the
evaluated episodes' expert demos. Before the runs, the dataset is generated (resuming) and the
feature cache of every encoder the variants use is filled, once.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from benchmarks.kinds.base import RunKind, Runs
from benchmarks.kinds.hookspecs import hookimpl

SHARED_SPLITS = ("train", "pseudo_valid")  # the splits whose features every run reads


class EmbodiedKind(RunKind):
    name = "embodied"
    unit = "episode"
    stages = ("performer", "questioner", "eval")
    default_split = "pseudo_test"
    metrics = ("sr", "pwsr")
    references = ("dialmat-no-mat", "baseline")
    robust_caption = (
        "robust accuracy on {split}'s expert demos: the fraction of a demo's steps whose action "
        "stays right (teacher-forced), mean over demos and seeds [95% two-level bootstrap CI]; "
        "L2 PGD, {steps} steps, on all four input projections, radius a fraction of each "
        "sample's clean norm r"
    )
    robust_unit = "demo"
    robust_axis = "teacher-forced action accuracy"
    attacked = "all four input projections"

    @property
    def config_class(self) -> type:
        from benchmarks.config import RunConfig

        return RunConfig

    def resolve(self, preset, arm, seed, overrides=None):
        from benchmarks.config import resolve

        return resolve(preset, arm, seed, overrides)

    def check(self, runs: Runs, split: str, questioner: str) -> None:
        from benchmarks.kinds.embodied.preflight import check_data, check_encoders, check_split
        from benchmarks.kinds.embodied.train import QUESTIONERS
        from benchmarks.tasks import TaskUnsupportedError, create_task

        if questioner not in QUESTIONERS:
            raise ValueError(f"unknown questioner {questioner!r}; valid: {', '.join(QUESTIONERS)}")
        first = next(iter(runs.values()))
        task = create_task(first.task.name)  # an unknown task fails here
        try:
            task.make_env()  # every run evaluates online: a task without an env fails now
        except TaskUnsupportedError as exc:
            raise ValueError(f"the ablation evaluates online, and {exc}") from None
        check_data(first, task)
        check_split(first, split)  # a misspelt split fails now, not after training
        check_encoders(runs.values())

    def prepare(self, runs: Runs, split: str, progress: bool) -> None:
        from benchmarks.infra.console import stage
        from benchmarks.kinds.embodied.preflight import prepare_data
        from benchmarks.tasks import create_task

        first = next(iter(runs.values()))
        task = create_task(first.task.name)
        with stage("data", f"{first.task.name} {first.task.preset} in {first.data}", progress):
            prepare_data(first, task, progress)
        splits = feature_splits(split, first)
        with stage("features", f"every encoder's, of {' and '.join(splits)}, cached", progress):
            features(task, runs.values(), splits, progress)

    @property
    def run_format(self) -> int:
        from benchmarks.kinds.embodied.folder import FORMAT

        return FORMAT

    def eval_file(self, folder, split, questioner) -> Path:
        from benchmarks.kinds.embodied.evaluate import eval_file

        return eval_file(folder, split, questioner)

    def stage_marks(self, folder, split, questioner) -> list[Path]:
        folder = Path(folder)
        marks = [folder / "performer" / "done", folder / "questioner.pt"]
        return [*marks, self.eval_file(folder, split, questioner)]

    def done(self, folder, config, split, questioner) -> bool:
        """Evaluated, with robust accuracy if the run's config asks for it (an evaluation from
        before it was measured gains it, without training or evaluating online again)."""
        from mat.shared.atomic import read_json

        path = self.eval_file(folder, split, questioner)
        if not path.exists():
            return False
        fix = "remove it and run the same command again: that run is evaluated again"
        return not config.eval.robust_radii or "robust" in read_json(path, fix)

    def first(self, config) -> bool:
        return bool(config.policy.mat.sites)  # MAT's extra passes: the longest runs

    def run(self, task, tracker=None) -> dict[str, Any]:
        from benchmarks.infra.tracking import catch_up
        from benchmarks.kinds.embodied.evaluate import eval_run
        from benchmarks.kinds.embodied.train import train_run

        on_epoch = tracker.epochs if tracker else None
        train_run(task.config, task.folder, progress=False, device=task.device, on_epoch=on_epoch)
        if tracker:
            catch_up(tracker, task.folder)
        return eval_run(
            task.folder, task.split, task.questioner, progress=False, device=task.device
        )

    def arm_rows(self, names: Sequence[str]) -> list[dict[str, Any]]:
        """Name, Table 1 label and the paper's numbers of each variant in `names`, in the order
        the variants registered (the table's); a name no plugin registers now keeps its name."""
        from policies.variants import variant_infos

        known = [e for e in variant_infos() if e.name in names]
        rows = [{"name": e.name, "label": e.label or e.name, "paper": e.paper} for e in known]
        seen = {e.name for e in known}
        return rows + [{"name": n, "label": n, "paper": None} for n in names if n not in seen]

    def run_line(self, summary: Mapping[str, Any]) -> str:
        return f"SR {summary['sr']:.3f}  PWSR {summary['pwsr']:.3f}"


def feature_splits(split: str, first) -> tuple[str, ...]:
    """The splits every run reads features of: train and pseudo_valid, and the evaluated split
    when robust accuracy is measured on its demos."""
    extra = first.eval.robust_radii and split not in SHARED_SPLITS
    return (*SHARED_SPLITS, split) if extra else SHARED_SPLITS


def features(task, configs, splits: Sequence[str], progress: bool) -> None:
    """The feature cache of every encoder the runs use, of `splits`: the same tables train_run
    and the robust evaluation build (train as capped), so that every run's lookups are cache
    hits (and no two runs in parallel encode the same split). Every variant's performer and
    MAT sites are built once too, so that one that cannot be fails before any run starts."""
    from benchmarks.config import home
    from benchmarks.kinds.embodied.data import demos_from_episodes, make_spec
    from benchmarks.kinds.embodied.preflight import check_mat
    from policies.data import Vocab, all_texts, cap_demos
    from policies.features import FeatureTables, Featurizer
    from policies.policy import Performer

    configs = list(configs)
    data = Path(configs[0].data)
    splits = {s: demos_from_episodes(task.load(data, s).episodes(), task) for s in splits}
    vocab = Vocab.build(all_texts(splits["train"]))
    seen = set()
    for config in configs:
        cfg, cap = config.policy, config.train.max_demos
        key = (cfg.text, cfg.image, cfg.encoders, cfg.encoder_options, cfg.image_grid, cap)
        if key not in seen:
            seen.add(key)
            featurizer = Featurizer(cfg, vocab)
            for split, demos in splits.items():
                demos = cap_demos(demos, cap) if split == "train" else demos
                FeatureTables(featurizer, demos, home() / "features", progress, split)
    built = set()
    for config in configs:
        if config.variant not in built:  # a variant's runs differ in their seeds alone
            built.add(config.variant)
            train = cap_demos(splits["train"], config.train.max_demos)
            spec = make_spec(config.variant, config.policy, task, train)
            check_mat(Performer(spec), config.seed)


@hookimpl
def register_kinds(register):
    register(
        "embodied",
        EmbodiedKind(),
        description="a DialMAT policy trained on subgoal episodes, evaluated online",
    )
