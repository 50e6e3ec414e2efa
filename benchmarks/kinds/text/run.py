"""One text run: fine-tune a sequence classifier through the Hugging Face Trainer, then measure it.

A run folder holds `run.json` (the config, the versions), `trainer/` (the Trainer's
checkpoints while it trains: a killed run resumes from the last one, bit for bit, the
method's state included), then `model/` with `model/done`, `history.json` (the Trainer's
log) and the mark `trained` once training has finished, then `eval/<split>.json`; the weights
are deleted once evaluated unless `train.keep_model`. The evaluation file has, per example,
clean correctness on the evaluated split (`heldout_acc`) and on the seen test (`seen_acc`), as
`units`, and robust correctness at each radius of `eval.robust_radii` (`robust`, in the block
`benchmarks.stats.metrics.demo_values` reads, one step per example). Every file is written
atomically.
"""

from __future__ import annotations

import contextlib
import json
import shutil
from pathlib import Path
from typing import Any

import torch

from benchmarks.infra.lock import folder_lock
from benchmarks.kinds.text.config import TextRunConfig
from mat.shared.atomic import atomic_dir, atomic_write_json, atomic_write_text, read_json
from policies.overrides import ConfigError, differences, from_data, to_data

FORMAT = 1  # of a text run's run.json
SITE = "input_embeddings"  # where the methods train and the attack perturbs
TRAINED = "trained"  # the mark of a finished training, kept when the weights are deleted


class TextRunFolderError(ValueError):
    """The folder holds another run, or is not a finished one."""


def train(config: TextRunConfig, out: str | Path, progress: bool = False, device: str = "cpu"):
    """Fine-tune the run's model into `out` (resuming a killed run); a folder of another run
    is refused, naming what differs."""
    out = Path(out)
    with folder_lock(out):
        task = text_task(config)
        examples = task.examples(config.data, "train")  # a missing split fails before a write
        _claim(out, config)
        if (out / TRAINED).exists():
            return
        tokenizer = make_tokenizer(config, [e.text for e in examples])
        torch.manual_seed(config.seed)  # the head's initial weights
        model = make_model(config, tokenizer, len(task.labels))
        trainer = _trainer(config, model, tokenizer, examples, out / "trainer", progress, device)
        with _quiet_transformers():  # its "mtime may not be reliable", on every resume
            trainer.train(resume_from_checkpoint=_last_checkpoint(out / "trainer"))
        for killed in out.glob(".model.*"):  # a save that was killed midway
            shutil.rmtree(killed, ignore_errors=True)
        shutil.rmtree(out / "model", ignore_errors=True)  # saved, then killed before TRAINED
        with atomic_dir(out / "model") as staging:
            trainer.save_model(str(staging))
            tokenizer.save_pretrained(str(staging))
        atomic_write_text(out / "model" / "done", "")
        # the Trainer's log, and a mark that outlives the weights (deleted once evaluated)
        atomic_write_json(out / "history.json", {"log": trainer.state.log_history})
        atomic_write_text(out / TRAINED, "")
        shutil.rmtree(out / "trainer", ignore_errors=True)  # its checkpoints: no longer needed


def evaluate(
    config: TextRunConfig, out: str | Path, split: str, progress: bool = False, device: str = "cpu"
):
    """Measure the trained run on `split` (and the seen test) on `device`; writes and returns
    its eval file. A finished evaluation is read back, not repeated."""
    from benchmarks.stats.metrics import robust_summary
    from mat.integrations.transformers import classifier_robust_accuracy

    out = Path(out)
    path = eval_file(out, split)
    if path.is_file():
        return read_json(path, _again(out))
    if not (out / "model" / "done").exists():
        raise TextRunFolderError(f"{out}: training has not finished; train it first")
    model, tokenizer = load_model(out, device)
    task = text_task(config)
    e = config.eval
    units: dict[str, Any] = {}
    result: dict[str, Any] = {"run": {"format": FORMAT, "config": to_data(config)}, "split": split}
    radii = [0.0, *e.robust_radii]
    for metric, name in (("heldout_acc", split), ("seen_acc", e.seen_split)):
        examples = task.examples(config.data, name)
        attacked = metric == "heldout_acc" and e.robust_radii
        measured = classifier_robust_accuracy(
            model,
            batches(tokenizer, examples, e.batch_size, config.model.max_length),
            radii if attacked else [0.0],
            steps=e.attack_steps,
            seed=config.seed,
            skip_wrong=True,  # the same outcomes; most held-out examples are wrong unattacked
        )
        correct = measured.correct.to(torch.int64)
        keys = [x.key for x in examples]
        units[metric] = {"keys": keys, "values": correct[:, 0].tolist()}
        if attacked:
            result["robust"] = {
                "attack": {
                    "radii": list(e.robust_radii),
                    "steps": e.attack_steps,
                    "norm": "l2",
                    "sets": {"all": [SITE]},
                },
                "demos": [
                    {"key": k, "steps": 1, "clean": c[0], "robust": {"all": c[1:]}}
                    for k, c in zip(keys, correct.tolist())
                ],
            }
    result["units"] = units
    summary = {"examples": len(units["heldout_acc"]["keys"])}
    summary |= {m: sum(u["values"]) / len(u["values"]) for m, u in units.items()}
    if "robust" in result:
        summary |= robust_summary(result["robust"])
    result["summary"] = summary
    atomic_write_json(path, result)
    if not config.train.keep_model:
        shutil.rmtree(out / "model", ignore_errors=True)
        atomic_write_text(out / "model.removed", "the weights were deleted once evaluated\n")
    return result


@contextlib.contextmanager
def _quiet_transformers():
    """transformers' own log at errors only, for the block (a worker's console is the table's)."""
    from transformers.utils import logging

    verbosity = logging.get_verbosity()
    logging.set_verbosity_error()
    try:
        yield
    finally:
        logging.set_verbosity(verbosity)


def logged_steps(out: str | Path) -> list[dict[str, Any]]:
    """The Trainer's training log (history.json) as tracking's rows: per logged step its loss,
    learning rate, gradient norm and the method's realised delta norms, at `epoch` = the step."""
    path = Path(out) / "history.json"
    log = read_json(path, _again(out))["log"] if path.is_file() else []
    rows = []
    for entry in log:
        if "loss" not in entry:  # the run's summary line, not a step's
            continue
        row = {"epoch": entry["step"], "train_loss": entry["loss"]}
        row |= {k: entry[v] for k, v in (("lr", "learning_rate"), ("grad_norm", "grad_norm"))
                if v in entry}  # fmt: skip
        for key in ("delta_norm", "delta_norm_relative"):
            sites = {k.split("/", 1)[1]: v for k, v in entry.items() if k.startswith(key + "/")}
            if sites:
                row[key] = sites
        rows.append(row)
    return rows


def _last_checkpoint(folder: Path) -> str | None:
    """The Trainer's latest whole checkpoint in `folder` (a killed run's), or None. The Trainer
    writes a checkpoint file by file, trainer_state.json last: a run killed while it wrote one
    leaves a partial folder, which is removed so that the run resumes from the one before."""
    from transformers.trainer_utils import PREFIX_CHECKPOINT_DIR

    found = sorted(
        (p for p in folder.glob(f"{PREFIX_CHECKPOINT_DIR}-*") if p.name.split("-")[-1].isdigit()),
        key=lambda p: int(p.name.split("-")[-1]),
        reverse=True,
    )
    for checkpoint in found:
        try:
            json.loads((checkpoint / "trainer_state.json").read_text())
        except (OSError, ValueError):  # partial: written when the run was killed
            shutil.rmtree(checkpoint, ignore_errors=True)
            continue
        return str(checkpoint)
    return None


def _again(folder: str | Path) -> str:
    """What to do about a damaged file of a run: what it held comes back only from running it
    again (evaluating again is training again once the weights are deleted)."""
    return f"remove the run's folder, {folder}, and run it again"


def eval_file(out: str | Path, split: str) -> Path:
    return Path(out) / "eval" / f"{split}.json"


def make_tokenizer(config: TextRunConfig, corpus: list[str]):
    """MiniLM's WordPiece tokenizer, or (random weights) one built from the training sentences."""
    if config.model.pretrained:
        from transformers import AutoTokenizer

        from encoders.minilm import packaged_folder

        return AutoTokenizer.from_pretrained(str(packaged_folder()))
    from encoders.deberta import train_tokenizer

    return train_tokenizer(sorted(set(corpus)))


def text_task(config: TextRunConfig):
    """The run's task, a sentence-classification one (`benchmarks.tasks.base.TextTask`)."""
    from benchmarks.tasks import create_task
    from benchmarks.tasks.base import TextTask

    task = create_task(config.task.name)
    if not isinstance(task, TextTask):
        raise TextRunFolderError(
            f"task {config.task.name!r} is not a sentence-classification task (a "
            "benchmarks.tasks.base.TextTask with labels and examples): the text kind cannot "
            "train on it; set task.name to one, e.g. wording"
        )
    return task


def make_model(config: TextRunConfig, tokenizer, labels: int):
    """A BERT sequence classifier over `labels` classes: MiniLM's weights, or from a config."""
    from transformers import BertConfig, BertForSequenceClassification
    from transformers.utils import logging

    logging.disable_progress_bar()  # "Loading weights" and "Writing model shards", every run

    m = config.model
    if m.pretrained:
        from encoders.minilm import packaged_folder

        with _quiet_transformers():  # the new head's "newly initialized" report, every run
            return BertForSequenceClassification.from_pretrained(
                str(packaged_folder()), num_labels=labels
            )
    bert = BertConfig(
        vocab_size=len(tokenizer),
        hidden_size=m.hidden_size,
        num_hidden_layers=m.layers,
        num_attention_heads=m.heads,
        intermediate_size=m.intermediate_size,
        max_position_embeddings=max(64, m.max_length),
        num_labels=labels,
        pad_token_id=tokenizer.pad_token_id,
    )
    return BertForSequenceClassification(bert)


def load_model(out: Path, device: str = "cpu"):
    """The fine-tuned model (eval mode, on `device`) and its tokenizer, from `out/model`."""
    from transformers import AutoTokenizer, BertForSequenceClassification

    folder = out / "model"
    if not folder.is_dir():
        raise TextRunFolderError(
            f"{out}: its weights are gone (deleted once evaluated, train.keep_model=false); "
            "train it again with --restart to measure it anew"
        )
    model = BertForSequenceClassification.from_pretrained(str(folder)).to(device).eval()
    return model, AutoTokenizer.from_pretrained(str(folder))


def batches(tokenizer, examples, size: int, max_length: int):
    """The examples as the model's batches, in order, each with its labels."""
    for start in range(0, len(examples), size):
        chunk = examples[start : start + size]
        batch = tokenizer(
            [x.text for x in chunk],
            padding=True,
            truncation=True,
            max_length=max_length,
            return_tensors="pt",
        )
        batch.pop("token_type_ids", None)
        batch["labels"] = torch.tensor([x.label for x in chunk])
        yield dict(batch)


class _Examples(torch.utils.data.Dataset):
    """Tokenized training examples, one dict each (the collator pads a batch)."""

    def __init__(self, tokenizer, examples, max_length: int):
        enc = tokenizer([x.text for x in examples], truncation=True, max_length=max_length)
        self.rows = [
            {"input_ids": ids, "attention_mask": mask, "labels": x.label}
            for ids, mask, x in zip(enc["input_ids"], enc["attention_mask"], examples)
        ]

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, i: int) -> dict:
        return self.rows[i]


def _trainer(config, model, tokenizer, examples, folder: Path, progress: bool, device: str):
    from transformers import DataCollatorWithPadding, PrinterCallback, Trainer, TrainingArguments

    from mat.integrations.transformers import AdversarialHFTrainer

    t = config.train
    args = TrainingArguments(
        output_dir=str(folder),
        num_train_epochs=t.epochs,
        per_device_train_batch_size=t.batch_size,
        learning_rate=t.lr,
        weight_decay=t.weight_decay,
        warmup_steps=t.warmup_ratio,  # a float in [0, 1): a ratio of the steps (transformers 5)
        lr_scheduler_type="linear",
        seed=t.seed,
        data_seed=t.seed,
        save_strategy="steps",
        save_steps=t.save_steps,
        save_total_limit=1,
        logging_steps=t.save_steps,
        report_to=[],
        disable_tqdm=not progress,
        dataloader_num_workers=0,
        use_cpu=device == "cpu",
    )
    kwargs = dict(
        model=model,
        args=args,
        train_dataset=_Examples(tokenizer, examples, config.model.max_length),
        data_collator=DataCollatorWithPadding(tokenizer),
    )
    if not config.method.name:
        trainer = Trainer(**kwargs)
    else:
        trainer = AdversarialHFTrainer(**kwargs, **config.method.trainer_kwargs())
    if not progress:  # without its bar the Trainer prints every log dict: the history has them
        trainer.remove_callback(PrinterCallback)
    return trainer


def _claim(out: Path, config: TextRunConfig) -> None:
    """Write run.json, or check that the one there is this run's."""
    from benchmarks.infra.folders import versions

    path = out / "run.json"
    if path.exists():
        info = read_json(path, _again(out))
        try:
            existing = from_data(TextRunConfig, info["config"])
        except (ValueError, KeyError, ConfigError) as exc:
            raise TextRunFolderError(
                f"{path} cannot be read ({exc}); remove the folder, or pass --restart"
            ) from None
        if existing == config:
            return
        diff = differences(to_data(config), to_data(existing))
        raise TextRunFolderError(
            f"{out} holds another run (differs in: {', '.join(diff)}); pass --restart to start "
            "over there, or another --out"
        )
    atomic_write_json(path, {"format": FORMAT, "config": to_data(config), "versions": versions()})
