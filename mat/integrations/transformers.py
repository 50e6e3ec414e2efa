"""Any `mat` method inside the Hugging Face `Trainer`, on the model's input embeddings.

What a user writes (model, `TrainingArguments` and data as for a plain `Trainer`):

    from mat.integrations.transformers import AdversarialHFTrainer

    trainer = AdversarialHFTrainer(model=model, args=args, train_dataset=train_dataset,
                                   method="freelb",
                                   options={"budget": 0.05, "radius": "relative"})
    trainer.train()

The words are the library's everywhere (`mat.create_perturbation(method, module, **options)`,
the run config's `mat.method` and `mat.options`): `method` is a registered method's name
(`mat.list_perturbations()`: moment, freelb, pgd, fgm, smart, r3f, neftune, random, and
plugins' once `encoders` is imported), `options` its options (`budget=` among them; `dialmat
perturbations -v` lists each method's; without them, a method that takes a budget gets
`DEFAULT_CONFIG`, 0.05 of each sample's clean embedding norm, and `{}` asks for the anchor's
own defaults). `AdversarialTrainer`'s options (`mat.TRAINER_OPTIONS`: steps, mode,
clean_weight, kl_weight, freeze_bn) go in `trainer_options`. A `mat.Perturbation` made already
(e.g. by `attach`), or a mapping of site names to them, goes in `perturbation` instead of a
method's name. The method's `mat.Schedule` decides the passes and whether the loss needs
logits. Each `training_step` runs the method's whole schedule on its micro-batch, the
attention mask as the padding mask; the optimizer step, clipping, scheduler, logging and
checkpoints stay the Trainer's. Evaluation and prediction run in eval mode, where the hook is
an exact no-op.

How it meets the Trainer's machinery:
- Gradient accumulation: every pass's loss is divided as the installed Trainer's own
  `training_step` divides its loss: by the micro-batches of the window, unless the loss is
  normalised over the window already (`loss_is_scaled_for_ga`, or a model that takes
  `num_items_in_batch`). The KL terms a schedule adds (SMART's, R3F's, `kl_weight`'s) are
  each micro-batch's mean, so they get 1/(the window's micro-batches) in every mode
  (`AdversarialTrainer.step(share=)`). The delta's gradient is that of the divided loss, so a
  window of two batches of b moves parameters and per-sample deltas as one batch of 2b would
  (the KL terms: of equal micro-batches, with logits of one shape). Caveat, the
  Trainer's as much as ours (transformers issue 47688): a head that accepts `**kwargs` but
  ignores `num_items_in_batch` (e.g. `BertForSequenceClassification` in transformers 5) gets
  its loss left undivided, so k accumulated batches give k times the gradient; set
  `trainer.model_accepts_loss_kwargs = False` after construction to have it divided.
- AMP: the accelerator's `GradScaler` is `AdversarialTrainer`'s `scaler`: each pass's loss is
  scaled for its backward, delta gradients are unscaled before a step, and an overflow skips
  that update (and the optimizer's step, as the scaler always does). Autocast is accelerate's.
- DDP: the step's trainer gets the wrapped model, so every backward of a step but the last runs
  in `no_sync()` (the Trainer already wraps a window's earlier micro-batches in it).
- Refused, with the reason: DeepSpeed and Megatron-LM (their engines own backward), FSDP (not
  tested yet), DataParallel (replicas in threads would share one delta), LOMO optimizers (a
  fused backward), `TrainingArguments.neftune_noise_alpha` alongside (use
  `method="neftune"`), and SMART, R3F or `kl_weight` through TRL's fused LM head.

Any Trainer subclass (`Seq2SeqTrainer`, TRL's `SFTTrainer`) takes the same step through
`AdversarialTrainingMixin` (first in the bases) or `adversarial(SFTTrainer)`. Packed rows
(TRL's packing and padding-free collator: position ids that restart inside a row) are passed
to the sites as `positions`, so each sequence is a sample of its own.

Training logs gain `adv_loss` (the mean perturbed-pass task loss, on `loss`'s scale in every
accumulation mode), `delta_norm/<site>` and `delta_norm_relative/<site>` (the realised size,
absolute and relative to the clean norm r); a realised size above 0.5 r is warned about once.
Each checkpoint folder also holds `mat_state.pt`, every site's state (its generator, a
persistent delta and moments, the update count): `train(resume_from_checkpoint=...)` restores
it, so a resumed run is the uninterrupted one, bit for bit. The default site's name is
`input_embeddings`.
"""

from __future__ import annotations

import contextlib
import io
import os
import warnings
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any, Literal, cast

import torch
from torch import nn
from transformers import Trainer

from mat.integrations import hf_stacks
from mat.integrations.hf_robust import ClassifierRobustness, classifier_robust_accuracy
from mat.integrations.hf_sites import (  # re-exported: this module is the public door
    DEFAULT_CONFIG,
    DEFAULT_SITE,
    attach,
    default_config,
    input_embeddings,
    unwrap,
)
from mat.perturbation import Perturbation
from mat.schedule import Schedule
from mat.shared.atomic import atomic_open
from mat.trainer import TRAINER_OPTIONS, AdversarialTrainer, StepStats

__all__ = [
    "DEFAULT_CONFIG",
    "DEFAULT_SITE",
    "STATE_FILE",
    "AdversarialHFTrainer",
    "AdversarialTrainingMixin",
    "ClassifierRobustness",
    "adversarial",
    "attach",
    "classifier_robust_accuracy",
    "default_config",
    "input_embeddings",
    "unwrap",
]

STATE_FILE = "mat_state.pt"  # in each checkpoint folder: every site's state, for exact resume
LARGE = 0.5  # a realised perturbation above this share of the clean norm r gets a warning

if TYPE_CHECKING:  # the mixin goes before a Trainer in the bases: type-check it as one
    from transformers.trainer_utils import TrainOutput

    _TrainerBase = Trainer
else:  # at run time a plain mixin; the class that uses it names the Trainer
    _TrainerBase = object


class AdversarialTrainingMixin(_TrainerBase):
    """The adversarial training step, for any `transformers.Trainer` subclass: put it first.

        class AdversarialSFTTrainer(AdversarialTrainingMixin, trl.SFTTrainer): ...
        class AdversarialSeq2SeqTrainer(AdversarialTrainingMixin, Seq2SeqTrainer): ...

    or `adversarial(SFTTrainer)`, which makes that class. `AdversarialHFTrainer` is the mixin
    over the plain `Trainer`. The mixin replaces the class's `training_step` (the class's
    `compute_loss`, `log`, data collation and everything else stay its own): each pass calls
    the class's `compute_loss`, asking for outputs only when the schedule compares logits. What
    a `compute_loss` records per call (TRL's `_metrics` and token count) is kept from the first
    pass alone, so the logs count each batch once; TRL's activation-offloading context, which
    its `training_step` enters, is entered around the whole step. A `compute_loss` whose logits
    carry no gradient (TRL's fused LM head recomputes them under no_grad) cannot serve SMART,
    R3F or `kl_weight`: TRL's is refused when the trainer is made, any other at the first step.

    Takes the Trainer's arguments, and: `method` (a registered method's name; default "moment",
    the paper's MAT) with its `options`, or `perturbation` (a `mat.Perturbation`, or a mapping
    of site names to them, already attached to this model); `trainer_options`
    (`AdversarialTrainer`'s, `mat.TRAINER_OPTIONS`: steps, mode, clean_weight, kl_weight,
    freeze_bn) and `perturbation_seed` (the generator's of a method named by `method`; default
    `args.seed`). `sites` maps site names to perturbations; `last_stats` is the `StepStats` of
    the latest micro-batch.

    The loss a step returns (and the Trainer logs as `loss`) is the clean pass's, the number a
    plain Trainer logs for that batch; methods without a clean pass (NEFTune, FreeLB's random
    start) return the perturbed passes' mean.

        trainer = AdversarialHFTrainer(model=model, args=args, train_dataset=data,
                                       method="smart", options={"weight": 10})
        trainer.train()
        trainer.last_stats.kl, trainer.sites["input_embeddings"].norm()
    """

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        # Behind a Trainer in the bases, the Trainer's own training_step would run and the
        # adversarial one never: say so when the class is made, not after a silent training.
        mro = cls.__mro__
        first = mro.index(AdversarialTrainingMixin)
        behind = [
            c.__name__
            for c in mro[1:first]
            if issubclass(c, Trainer) and not issubclass(c, AdversarialTrainingMixin)
        ]
        if behind:
            raise TypeError(
                f"{cls.__name__}: AdversarialTrainingMixin must come before "
                f"{', '.join(behind)} in the bases (class {cls.__name__}("
                f"AdversarialTrainingMixin, {behind[0]})), or its training_step is never run"
            )

    def __init__(
        self,
        *args: Any,
        method: str | None = None,
        options: Mapping[str, Any] | None = None,
        perturbation: Perturbation | Mapping[str, Perturbation] | None = None,
        trainer_options: Mapping[str, Any] | None = None,
        perturbation_seed: int | None = None,
        **kwargs: Any,
    ) -> None:
        self.last_stats: StepStats | None = None
        self._since_log: list[tuple[float, dict[str, float], dict[str, float]]] = []
        self._logged_step = 0  # the optimizer step the current log window started at
        self._resume_from: str | None = None  # a checkpoint whose site states load next step
        self._warned: set[str] = set()
        who = type(self).__name__
        # Every option is checked before anything is attached, and those that need no Trainer
        # before the Trainer is made (it may move the model): a failed construction leaves the
        # model as it was, and a corrected retry on it attaches one hook, not two.
        given = kwargs.get("args", args[1] if len(args) > 1 else None)
        if getattr(given, "fsdp", None):  # before the Trainer starts one
            hf_stacks.refuse_engine(who, "FSDP")
        self.trainer_options = _trainer_options(who, trainer_options)
        if not (perturbation_seed is None or _is_int(perturbation_seed)):
            raise TypeError(f"{who}: perturbation_seed must be an int, got {perturbation_seed!r}")
        if perturbation is None:
            if not isinstance(method, (str, type(None))):
                raise TypeError(
                    f"{who}: method must be a registered method's name "
                    f"(mat.list_perturbations()), got {type(method).__name__}; a "
                    f"mat.Perturbation made already goes in perturbation="
                )
            self._method: str | None = "moment" if method is None else method
            self._options = _method_options(who, self._method, options)
            self.sites: dict[str, Perturbation] = {}
        else:
            if method is not None or options is not None:
                raise TypeError(
                    f"{who}: pass a method by name (method=, options=) or a perturbation made "
                    f"already (perturbation=), not both; a made one takes its options when made"
                )
            if perturbation_seed is not None:  # it would be ignored: say so, not drop it
                raise TypeError(
                    f"{who}: perturbation_seed seeds a method named by method=; a perturbation "
                    f"made already took its seed when made (create_perturbation(..., seed=))"
                )
            self._method, self._options = None, {}
            self.sites = _named(perturbation)
        self._model: nn.Module | None = None  # the unwrapped model the sites were checked on
        self._embeddings: nn.Module | None = None
        # The model whose checkpointed layers were checked against the sites, at its first
        # step (the Trainer turns checkpointing on in train(), after this constructor).
        self._checked: nn.Module | None = None
        model = kwargs.get("model", args[0] if args else None)
        schedule = None if model is None else self._check_sites(model)
        super().__init__(*args, **kwargs)
        hf_stacks.refuse_unsupported(who, self)
        assert self.model is not None  # the Trainer refuses neither a model nor a model_init
        if schedule is None:  # model_init: the model exists only now
            schedule = self._check_sites(self.model)
        hf_stacks.refuse_schedule(who, type(self), self.args, schedule)
        self.perturbation_seed = self.args.seed if perturbation_seed is None else perturbation_seed
        self._follow(self.model)  # the method attached last, every check above passed

    @property
    def perturbation(self) -> Perturbation:
        """The one site's perturbation (an error when there are several: use `sites`)."""
        if len(self.sites) != 1:
            raise AttributeError(
                f"{type(self).__name__} has {len(self.sites)} sites ({', '.join(self.sites)}); "
                f"use trainer.sites[name]"
            )
        return next(iter(self.sites.values()))

    def training_step(
        self,
        model: nn.Module,
        inputs: dict[str, torch.Tensor | Any],
        num_items_in_batch: torch.Tensor | int | None = None,
    ) -> torch.Tensor:
        """All the method's forwards and backwards on one micro-batch; returns the detached
        loss, divided for gradient accumulation as the Trainer divides its own."""
        self._follow(model)
        if self._resume_from is not None:
            self._load_sites(self._resume_from)
            self._resume_from = None
        prepare = getattr(self, "_prepare_context_parallel_inputs", None)  # recent Trainers
        cp_context, inputs = prepare(model, inputs) if prepare else (contextlib.nullcontext, inputs)
        # TRL's trainers enter activation offloading in their training_step, which this replaces
        offload = getattr(self, "maybe_activation_offload_context", None)
        records = hf_stacks.first_pass_records(self)
        with cp_context(), offload or contextlib.nullcontext(), records:
            model.train()
            if callable(train := getattr(self.optimizer, "train", None)):  # schedule-free ones
                train()
            inputs = self._prepare_inputs(inputs)
            self._check_inputs(inputs)
            divisor = self._ga_divisor(num_items_in_batch)
            # Built per step: the wrapped model (DDP) and the scaler exist once train() has
            # prepared them, and the trainer itself holds no state between steps.
            adversarial = AdversarialTrainer(
                self.sites,
                model=model,
                scaler=getattr(self.accelerator, "scaler", None),
                **self.trainer_options,
            )
            if self._checked is not self._model:  # once per model: not a walk every step
                hf_stacks.refuse_checkpointing_conflicts(
                    type(self).__name__, model, self.sites, adversarial.schedule
                )
                self._checked = self._model
            closure = self._closure(
                model, inputs, num_items_in_batch, divisor, adversarial.needs_logits
            )
            stats = adversarial.step(
                closure,
                masks=self._masks(inputs),
                positions=self._positions(inputs),
                share=1.0 / self._window(),
            )
        self.last_stats = stats
        # adv_loss as divided as the returned loss: the log treats both the same way.
        if not self._since_log:  # a log window starts (after a log, or on a resume)
            self._logged_step = self.state.global_step
        self._since_log.append((stats.adv_loss, stats.delta_norm, stats.delta_norm_relative))
        self._warn_if_large(stats)
        return torch.tensor(stats.loss, device=self.args.device)

    def train(
        self, resume_from_checkpoint: str | bool | None = None, *args: Any, **kwargs: Any
    ) -> TrainOutput:
        """The Trainer's `train`; resuming from a checkpoint also restores every site's state
        (its generator, a persistent delta and moments, the update count) from the
        checkpoint's `mat_state.pt`, so the resumed run is the uninterrupted one."""
        path = resume_from_checkpoint
        if path is True:
            from transformers.trainer_utils import get_last_checkpoint

            path = get_last_checkpoint(self.args.output_dir)
        self._resume_from = path if isinstance(path, str) else None
        return super().train(resume_from_checkpoint, *args, **kwargs)

    def _save_rng_state(self, output_dir: str) -> None:
        # The Trainer saves its RNG states in each checkpoint folder; the sites' go beside them.
        super()._save_rng_state(output_dir)
        state = {name: pert.state_dict() for name, pert in self.sites.items()}
        path = os.path.join(output_dir, self._state_file())
        # To memory, then written: torch's writer turns a refused write (a full disk) into a
        # RuntimeError naming neither file nor cause, where Python's write raises the OSError
        # (atomic_open names the file). Atomic: a killed save leaves the old file or none.
        buffer = io.BytesIO()
        torch.save(state, buffer)
        with atomic_open(path, "wb") as f:
            f.write(buffer.getbuffer())

    def _load_sites(self, checkpoint: str) -> None:
        path = os.path.join(checkpoint, self._state_file())
        if not os.path.isfile(path):
            warnings.warn(
                f"{type(self).__name__}: {path} is missing (a checkpoint saved without it); the "
                f"sites start afresh, so the resumed run will differ from an uninterrupted one",
                stacklevel=2,
            )
            return
        saved = torch.load(path, map_location="cpu", weights_only=False)
        missing = sorted(set(self.sites) - set(saved))
        if missing:
            raise ValueError(
                f"{type(self).__name__}: {path} holds sites {sorted(saved)}, not {missing}; "
                f"resume with the same perturbation"
            )
        for name, pert in self.sites.items():
            pert.load_state_dict(saved[name])

    def _state_file(self) -> str:
        if self.args.world_size > 1:  # one per process, as the Trainer's rng_state_<i>.pth
            return STATE_FILE.replace(".pt", f"_{self.args.process_index}.pt")
        return STATE_FILE

    def _warn_if_large(self, stats: StepStats) -> None:
        for name, share in stats.delta_norm_relative.items():
            if share > LARGE and name not in self._warned:
                self._warned.add(name)
                warnings.warn(
                    f"{type(self).__name__}: site {name!r} adds a perturbation of "
                    f"{share:.2f} r, r the norm of its clean output: as large as the signal, "
                    f"the model may not learn; a relative budget (options="
                    f"{{'budget': 0.05, 'radius': 'relative'}}) keeps it a fraction of r",
                    stacklevel=3,
                )

    def log(self, logs: dict[str, float], *args: Any, **kwargs: Any) -> None:
        """The Trainer's log, with `adv_loss`, `delta_norm/<site>` and
        `delta_norm_relative/<site>` (means over the micro-batches since the last log) beside a
        training log's `loss`."""
        if "loss" in logs and self._since_log:
            n = len(self._since_log)
            # As the Trainer computes `loss`: the returned (divided) losses summed, over the
            # optimizer steps since the last log; the same scale in every accumulation mode.
            steps = max(1, self.state.global_step - self._logged_step)
            logs = {**logs, "adv_loss": sum(entry[0] for entry in self._since_log) / steps}
            columns: tuple[tuple[str, Literal[1, 2]], ...] = (
                ("delta_norm", 1),
                ("delta_norm_relative", 2),
            )
            for key, column in columns:
                for name in self._since_log[-1][column]:
                    norms = [entry[column].get(name, 0.0) for entry in self._since_log]
                    logs[f"{key}/{name}"] = sum(norms) / n
            self._since_log = []
        super().log(logs, *args, **kwargs)

    # -- pieces -----------------------------------------------------------------------------

    def _closure(
        self,
        model: nn.Module,
        inputs: Mapping[str, Any],
        num_items_in_batch: torch.Tensor | int | None,
        divisor: int,
        needs_logits: bool,
    ) -> Callable[[], Any]:
        extra = {} if num_items_in_batch is None else {"num_items_in_batch": num_items_in_batch}

        who = type(self).__name__

        def closure() -> Any:
            with self.compute_loss_context_manager():
                # A fresh dict each pass: compute_loss pops "labels" when it smooths them. The
                # outputs only when a term compares logits: TRL's SFTTrainer computes them with
                # an extra forward when asked.
                out = self.compute_loss(model, dict(inputs), return_outputs=needs_logits, **extra)
            if not needs_logits:
                loss = cast(torch.Tensor, out)  # annotated as a union; without outputs, the loss
                return loss / divisor if divisor != 1 else loss
            loss, outputs = out
            if divisor != 1:
                loss = loss / divisor
            logits = _logits(outputs)
            if logits is None:
                raise TypeError(
                    f"{who}: {type(outputs).__name__} output has no logits; this schedule "
                    f"compares perturbed with clean logits (SMART, R3F, kl_weight > 0)"
                )
            if loss.requires_grad and not logits.requires_grad:
                raise ValueError(
                    f"{who}: compute_loss returns logits without a gradient (TRL's fused LM "
                    f"head recomputes them under no_grad), and SMART, R3F and kl_weight > 0 "
                    f"backpropagate through them; use an ascent method or NEFTune, or a "
                    f"compute_loss whose outputs keep the logits' graph"
                )
            return loss, logits

        return closure

    def _window(self) -> int:
        """The micro-batches of the current accumulation window (the last may be shorter)."""
        return int(
            getattr(self, "current_gradient_accumulation_steps", None)
            or self.args.gradient_accumulation_steps
        )

    def _ga_divisor(self, num_items_in_batch: torch.Tensor | int | None) -> int:
        """What the Trainer's own training_step divides the loss by: the window's micro-batches,
        or 1 when the loss is normalised over the window already."""
        scaled = getattr(self, "loss_is_scaled_for_ga", None)  # a Trainer attribute, set or not
        if scaled is None:
            counted = getattr(self, "model_accepts_loss_kwargs", False)
            counted = counted and num_items_in_batch is not None  # the model divides by the count
            own_loss = getattr(self, "compute_loss_func", None) is not None
            scaled = counted or own_loss
        return 1 if scaled else self._window()

    def _masks(self, inputs: Mapping[str, Any]) -> dict[str, torch.Tensor] | None:
        # The attention mask fits the embeddings' leading axes (B, L) when it is input_ids'
        # shape; a site elsewhere in the model gets no mask.
        mask, ids = inputs.get("attention_mask"), inputs.get("input_ids")
        if not (isinstance(mask, torch.Tensor) and isinstance(ids, torch.Tensor)):
            return None
        if mask.shape != ids.shape:
            return None
        if bool(mask.all()):  # nothing padded (full or packed rows): no mask to multiply by
            return None
        return {n: mask for n, p in self.sites.items() if p.module is self._embeddings}

    def _positions(self, inputs: Mapping[str, Any]) -> dict[str, torch.Tensor] | None:
        # Packed rows (several sequences to a row: TRL's packing and padding-free collator)
        # show as position ids that restart inside a row; only then are they the sites' layout.
        positions, ids = inputs.get("position_ids"), inputs.get("input_ids")
        if not (isinstance(positions, torch.Tensor) and isinstance(ids, torch.Tensor)):
            return None
        if positions.shape != ids.shape or positions.ndim != 2 or positions.shape[1] < 2:
            return None
        if bool((positions[:, 1:] == positions[:, :-1] + 1).all()):
            return None  # one sequence per row
        return {n: positions for n, p in self.sites.items() if p.module is self._embeddings}

    def _check_inputs(self, inputs: Mapping[str, Any]) -> None:
        on_embeddings = [n for n, p in self.sites.items() if p.module is self._embeddings]
        if on_embeddings and inputs.get("input_ids") is None and "inputs_embeds" in inputs:
            raise ValueError(
                f"{type(self).__name__}: the batch passes inputs_embeds, so the input embeddings "
                f"never run and site(s) {on_embeddings} would perturb nothing; pass input_ids, "
                f"or attach the site to another module"
            )

    def _check_sites(self, model: nn.Module) -> Schedule:
        """The schedule the sites run on `model`, every option checked (the method's by making
        it on the model's input embeddings, taken off again at once: its factory sees the
        module it will be given; steps, mode and the weights by the library's own messages,
        not at the first training step), with nothing left attached."""
        if self._method is None:
            self._check_inside(unwrap(model))
            return AdversarialTrainer(self.sites, model=model, **self.trainer_options).schedule
        probe = attach(unwrap(model), self._method, **self._options)
        try:
            sites = {probe.name: probe}
            return AdversarialTrainer(sites, model=model, **self.trainer_options).schedule
        finally:
            probe.remove()

    def _check_inside(self, inner: nn.Module) -> None:
        """A given Perturbation must perturb a module of the model being trained."""
        modules = {id(m) for m in inner.modules()}
        outside = [n for n, p in self.sites.items() if id(p.module) not in modules]
        if outside:
            raise ValueError(
                f"{type(self).__name__}: site(s) {outside} perturb modules that are not part "
                f"of the {type(inner).__name__} being trained; attach them to this model "
                f"(with model_init, pass the method's name instead)"
            )

    def _follow(self, model: nn.Module) -> None:
        """Keep the sites on the model being trained: a method given by name is attached (again,
        when model_init made a new model); a given Perturbation must be inside the model."""
        inner = unwrap(model)
        if inner is self._model:
            return
        try:
            self._embeddings = input_embeddings(inner)
        except TypeError:
            if self._method is not None:
                raise
            self._embeddings = None  # a plain nn.Module with the user's own sites
        if self._method is not None:
            for pert in self.sites.values():
                pert.remove()
            pert = attach(inner, self._method, seed=self.perturbation_seed, **self._options)
            self.sites = {pert.name: pert}
        else:
            self._check_inside(inner)
        self._model = inner


class AdversarialHFTrainer(AdversarialTrainingMixin, Trainer):
    """The plain `transformers.Trainer` with the adversarial step (`AdversarialTrainingMixin`).

    >>> issubclass(AdversarialHFTrainer, Trainer), AdversarialHFTrainer.__mro__[1].__name__
    (True, 'AdversarialTrainingMixin')
    """


_MADE: dict[type, type] = {}  # adversarial(cls): one class per base, so isinstance holds


def adversarial(trainer_class: type[Trainer]) -> type[Trainer]:
    """`trainer_class` (any `transformers.Trainer` subclass) with the adversarial training
    step: `AdversarialTrainingMixin` put first in its bases. The same class each call.

    >>> from transformers import Seq2SeqTrainer
    >>> Adv = adversarial(Seq2SeqTrainer)
    >>> Adv.__name__, issubclass(Adv, Seq2SeqTrainer), adversarial(Seq2SeqTrainer) is Adv
    ('AdversarialSeq2SeqTrainer', True, True)
    >>> adversarial(Trainer) is AdversarialHFTrainer
    True
    """
    if not (isinstance(trainer_class, type) and issubclass(trainer_class, Trainer)):
        raise TypeError(
            f"adversarial: expected a transformers.Trainer subclass (Trainer, Seq2SeqTrainer, "
            f"trl.SFTTrainer, ...), got {trainer_class!r}"
        )
    if trainer_class is Trainer:
        return AdversarialHFTrainer
    if issubclass(trainer_class, AdversarialTrainingMixin):
        return trainer_class
    if trainer_class not in _MADE:
        name = f"Adversarial{trainer_class.__name__}"
        _MADE[trainer_class] = type(
            name,
            (AdversarialTrainingMixin, trainer_class),
            {"__module__": __name__, "__qualname__": name},
        )
    return _MADE[trainer_class]


def _trainer_options(who: str, options: Mapping[str, Any] | None) -> dict[str, Any]:
    """`trainer_options`, checked to be a mapping of `AdversarialTrainer`'s options."""
    if not isinstance(options, (Mapping, type(None))):
        raise TypeError(
            f"{who}: trainer_options must be a mapping of AdversarialTrainer's options "
            f"({', '.join(TRAINER_OPTIONS)}), e.g. {{'steps': 3}}, got "
            f"{type(options).__name__} {options!r}"
        )
    options = dict(options or {})
    unknown = sorted(set(options) - set(TRAINER_OPTIONS))
    if unknown:
        taken = [k for k in unknown if k in ("model", "scaler")]
        why = f" ({', '.join(taken)}: set by the trainer)" if taken else ""
        raise TypeError(
            f"{who}: unknown trainer_options option(s) {', '.join(unknown)}{why}; "
            f"valid: {', '.join(TRAINER_OPTIONS)}"
        )
    return options


def _method_options(who: str, method: str, options: Mapping[str, Any] | None) -> dict[str, Any]:
    """The named method's options: `options`, checked to be a mapping of its own options, or
    by default `default_config(method)`."""
    if options is None:
        return default_config(method)
    if not isinstance(options, Mapping):
        raise TypeError(
            f"{who}: options must be a mapping of the method's options (e.g. "
            f"{DEFAULT_CONFIG}; `dialmat perturbations -v` lists each method's), got "
            f"{type(options).__name__} {options!r}"
        )
    misplaced = sorted(set(options) & set(TRAINER_OPTIONS))
    if misplaced:
        raise TypeError(
            f"{who}: {', '.join(misplaced)} in options are AdversarialTrainer's options: pass "
            f"them in trainer_options (options holds the method's own, `dialmat perturbations "
            f"-v`)"
        )
    return dict(options)


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _named(sites: Perturbation | Mapping[str, Perturbation]) -> dict[str, Perturbation]:
    if isinstance(sites, Perturbation):
        return {sites.name: sites}
    if isinstance(sites, Mapping) and sites:
        return dict(sites)
    raise TypeError(
        f"AdversarialHFTrainer: perturbation must be a mat.Perturbation or a mapping of site "
        f"names to them (a method's name goes in method=), got {type(sites).__name__}"
    )


def _logits(outputs: Any) -> torch.Tensor | None:
    """The logits in a model's output: a ModelOutput's or dict's "logits", a tuple's second
    element (the first is the loss), or the tensor itself."""
    if isinstance(outputs, Mapping):  # ModelOutput is an OrderedDict
        logits = outputs.get("logits")
    elif isinstance(outputs, (tuple, list)):
        logits = outputs[1] if len(outputs) > 1 else None
    else:
        logits = outputs
    return logits if isinstance(logits, torch.Tensor) else None
