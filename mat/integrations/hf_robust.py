"""Robust accuracy of a Hugging Face sequence classifier: `mat.attack` over a whole data set.

`classifier_robust_accuracy(model, batches, radii)` runs `mat.attack.robust_accuracy` on each
batch at the model's input embeddings, the attention mask as the site's mask (pad positions get
no delta and do not count in the ball or in the clean norm r), and gathers every example's
outcome at every radius. An example is robust at a radius only if the model gets it right at
the clean point and at every iterate of the attack (`mat.attack`).
"""

from __future__ import annotations

import difflib
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from mat.attack import RobustAccuracy, robust_accuracy
from mat.integrations.hf_sites import input_embeddings

WHO = "classifier_robust_accuracy"


@dataclass(frozen=True)
class ClassifierRobustness:
    """Per radius, the accuracy under attack over all examples, and each example's outcome."""

    radii: tuple[float, ...]  # as given; 0 is the clean point
    accuracy: tuple[float, ...]  # per radius: the fraction of examples robust there
    loss: tuple[float, ...]  # per radius: the mean cross-entropy at the attack's final iterate
    correct: torch.Tensor  # bool (examples, radii), on the CPU, rows in the batches' order
    examples: int  # rows of `correct`: every example of every batch


def classifier_robust_accuracy(
    model: nn.Module,
    batches: Iterable[Mapping[str, Any]],
    radii: Sequence[float],
    *,
    steps: int = 3,
    step_size: float | None = None,
    norm: str = "l2",
    radius: str = "relative",
    random_start: bool = False,
    site: nn.Module | str | None = None,
    seed: int = 0,
    device: torch.device | str | None = None,
    skip_wrong: bool = False,
) -> ClassifierRobustness:
    """Accuracy of a classifier under an L2 (or Linf) PGD attack on its input embeddings, at
    each radius in `radii` (0: the clean accuracy).

    `model` is a transformers `*ForSequenceClassification`, PEFT-wrapped or not, or any module
    that takes a batch's keys but "labels" and returns logits (B, C) (a tensor, or an output
    with `.logits`). `batches` is an iterable of dicts of tensors, e.g. a `DataLoader` with a
    collator: each has "labels" (B,), class indices, and the model's inputs; tensors go to
    `device` (default: the device of the model's first parameter). `site` is the module whose
    output is attacked, or its name in `model.named_modules()`; by default the model's input
    (word) embeddings, found through PEFT and other wrappers. A batch's "attention_mask" is the
    site's mask, so the site's output must lead with (B, L).

    Each example is one group (`granularity="sample"`): its delta lies in an L2 ball over its
    real tokens of radius eps, or with `radius="relative"` (the default) eps times r, the norm
    of that example's clean embeddings over its real tokens. `steps`, `step_size` (default
    2.5 * eps / steps), `norm`, `random_start` and `seed` are `mat.attack.pgd`'s; batch i's
    random start is drawn with seed + i. Without a random start the attack is deterministic and
    each example's outcome is its own: batch sizes and padding change nothing but float noise.

    `skip_wrong=True` attacks only the examples the model gets right at the clean point: one
    it gets wrong cannot be robust at any radius, so `correct` and `accuracy` are the same, in a
    fraction of the time where clean accuracy is low (float noise aside, as for batch sizes;
    with a random start the draws differ). `loss` at a radius > 0 is then the mean over the
    examples attacked (nan if none was).

    The model is measured in eval mode: every module is set to eval for the measurement and its
    own training flag is restored afterwards. Parameters, their `.grad` and the global RNG are
    untouched (the attack differentiates its deltas only and draws from its own generator;
    iterating a `DataLoader` draws its base seed from the global RNG, as any loop over it would).

    >>> from transformers import BertConfig, BertForSequenceClassification
    >>> _ = torch.manual_seed(0)
    >>> bert = BertForSequenceClassification(BertConfig(
    ...     vocab_size=30, hidden_size=8, num_hidden_layers=1, num_attention_heads=2,
    ...     intermediate_size=16))
    >>> batch = {"input_ids": torch.randint(1, 30, (4, 6)), "attention_mask": torch.ones(4, 6),
    ...          "labels": torch.tensor([0, 1, 0, 1])}
    >>> result = classifier_robust_accuracy(bert, [batch], [0.0, 0.5])
    >>> result.correct.shape, result.examples, bert.training  # training mode is given back
    (torch.Size([4, 2]), 4, True)
    """
    radii = _check_radii(radii)
    if not isinstance(model, nn.Module):
        raise TypeError(f"{WHO}: model must be an nn.Module, got {type(model).__name__}")
    name, module = _site(model, site)
    if device is None:
        device = next((p.device for p in model.parameters()), torch.device("cpu"))
    flags = [(m, m.training) for m in model.modules()]

    def attack(
        i: int, inputs: dict, labels: torch.Tensor, mask: Any, at: list[float]
    ) -> RobustAccuracy:
        def forward() -> torch.Tensor:
            return _logits(model(**inputs), i, labels)

        return robust_accuracy(
            forward,
            labels,
            {name: module},
            at,
            steps=steps,
            step_size=step_size,
            norm=norm,
            radius=radius,
            random_start=random_start,
            granularity="sample",
            masks=None if mask is None else {name: mask},
            seed=seed + i,
            model=model,
        )

    rows, losses, seen, attacked = [], [], 0, 0
    try:
        model.eval()
        for i, batch in enumerate(batches):
            inputs, labels, mask = _split(batch, i, device)
            if not skip_wrong:
                result = attack(i, inputs, labels, mask, radii)
                rows.append(torch.stack(result.robust, dim=1))
                losses.append([loss * len(labels) for loss in result.loss])  # batch means: weigh
            else:
                row, loss, right = _right_only(attack, i, inputs, labels, mask, radii)
                rows.append(row)
                losses.append(loss)
                attacked += right
            seen += len(labels)
    finally:
        for m, training in flags:  # each module's own flag: a model may mix train and eval
            m.training = training
    if not rows:
        raise ValueError(
            f"{WHO}: batches gave no batch; pass an iterable of dicts with 'labels' and the "
            f"model's inputs, e.g. a DataLoader"
        )
    correct = torch.cat(rows)
    counts = [seen if r == 0 or not skip_wrong else attacked for r in radii]
    return ClassifierRobustness(
        radii=tuple(radii),
        accuracy=tuple(correct.double().mean(dim=0).tolist()),  # 0.8, not 0.800000011
        loss=tuple(sum(c) / n if n else math.nan for c, n in zip(zip(*losses), counts)),
        correct=correct,
        examples=seen,
    )


def _right_only(
    attack: Any, i: int, inputs: dict, labels: torch.Tensor, mask: Any, radii: list[float]
) -> tuple[torch.Tensor, list[float], int]:
    """One batch with `skip_wrong`: the clean pass, then the attack on the examples it got
    right alone. Each example's outcome per radius (False where wrong at the clean point), the
    summed loss per radius (clean: every example; attacked: those attacked) and how many were
    attacked."""
    clean = attack(i, inputs, labels, mask, [0.0])
    right = clean.robust[0]
    row = torch.zeros(len(labels), len(radii), dtype=torch.bool)
    loss = [clean.loss[0] * len(labels) if r == 0 else 0.0 for r in radii]
    at = [r for r in radii if r > 0]
    index = right.nonzero().squeeze(1)
    if at and len(index):
        on = index.to(labels.device)
        part = {k: v[on] if _per_example(v, len(labels)) else v for k, v in inputs.items()}
        result = attack(i, part, labels[on], None if mask is None else mask[on], at)
        for j, r in enumerate(radii):
            if r > 0:
                row[index, j] = result.robust[at.index(r)]
                loss[j] = result.loss[at.index(r)] * len(index)
    row[:, [j for j, r in enumerate(radii) if r == 0]] = right.unsqueeze(1)
    return row, loss, len(index)


def _per_example(value: Any, batch: int) -> bool:
    """Whether a model input has one row per example (it is sliced with them)."""
    return isinstance(value, torch.Tensor) and value.ndim > 0 and value.shape[0] == batch


def _check_radii(radii: Any) -> list[float]:
    ok = isinstance(radii, (list, tuple)) and len(radii) > 0
    ok = ok and all(
        isinstance(r, (int, float)) and not isinstance(r, bool) and 0 <= r < math.inf for r in radii
    )
    if not ok:
        raise ValueError(
            f"{WHO}: radii must be a non-empty list of numbers >= 0 and finite (0 is the clean "
            f"point), e.g. [0.0, 0.05, 0.1], got {radii!r}"
        )
    return [float(r) for r in radii]


def _site(model: nn.Module, site: nn.Module | str | None) -> tuple[str, nn.Module]:
    """The attacked module and its name in the model: the input embeddings by default."""
    names = {id(m): n for n, m in model.named_modules()}
    if site is None:
        site = input_embeddings(model)
    elif isinstance(site, str):
        modules = dict(model.named_modules())
        if site not in modules:
            close = difflib.get_close_matches(site, list(modules), n=3)
            hint = f"did you mean: {', '.join(close)}? " if close else ""
            raise ValueError(
                f"{WHO}: {type(model).__name__} has no module named {site!r}; {hint}a site is "
                f"a name from model.named_modules(), a module of the model, or None (the "
                f"input embeddings)"
            )
        site = modules[site]
    if not isinstance(site, nn.Module) or id(site) not in names:
        what = type(site).__name__
        raise ValueError(
            f"{WHO}: site {what} is not a module of {type(model).__name__}; pass one of "
            f"model.modules() (e.g. model.get_input_embeddings()), its name, or None"
        )
    return names[id(site)] or type(model).__name__, site


def _split(batch: Any, i: int, device: Any) -> tuple[dict, torch.Tensor, Any]:
    """A batch's model inputs (on `device`), its labels and its attention mask."""
    if not isinstance(batch, Mapping):
        raise TypeError(
            f"{WHO}: batch {i} is a {type(batch).__name__}; each batch must be a dict of "
            f"tensors with 'labels' and the model's inputs (a DataLoader with a collator)"
        )
    if "labels" not in batch:
        raise ValueError(
            f"{WHO}: batch {i} has no 'labels' (keys: {', '.join(map(str, batch))}); each "
            f"batch needs 'labels' (B,), the class index of each example"
        )
    labels = batch["labels"]
    if not isinstance(labels, torch.Tensor) or labels.is_floating_point() or labels.ndim != 1:
        what = f"{labels.dtype} {tuple(labels.shape)}" if torch.is_tensor(labels) else labels
        raise ValueError(
            f"{WHO}: batch {i}'s labels must be an integer tensor (B,) of class indices, got {what}"
        )
    inputs = {
        k: v.to(device) if isinstance(v, torch.Tensor) else v
        for k, v in batch.items()
        if k != "labels"  # the model would compute its own loss: the attack computes its own
    }
    return inputs, labels.to(device), inputs.get("attention_mask")


def _logits(output: Any, i: int, labels: torch.Tensor) -> torch.Tensor:
    """The logits of a model's output (a tensor, `.logits`, a dict's or a tuple's first), its
    labels checked against them."""
    if isinstance(output, Mapping) and "logits" in output:
        logits = output["logits"]
    elif isinstance(getattr(output, "logits", None), torch.Tensor):
        logits = output.logits
    elif isinstance(output, (tuple, list)) and output:
        logits = output[0]
    else:
        logits = output
    if not isinstance(logits, torch.Tensor) or logits.ndim != 2:
        what = tuple(logits.shape) if torch.is_tensor(logits) else type(logits).__name__
        raise ValueError(
            f"{WHO}: batch {i}: the model must return logits (B, C), a tensor or an output "
            f"with .logits, got {what}"
        )
    classes = logits.shape[-1]
    wrong = labels[(labels < 0) | (labels >= classes)]
    if len(wrong):
        raise ValueError(
            f"{WHO}: batch {i}: labels must be class indices in [0, {classes}) for logits of "
            f"shape {tuple(logits.shape)}, got {wrong[0].item()}"
        )
    return logits
