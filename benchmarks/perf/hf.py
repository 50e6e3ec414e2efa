"""Inside the Hugging Face Trainer, side by side with its peers: a tiny causal LM and a tiny BERT.

Every arm is a `transformers.Trainer` (or `AdversarialHFTrainer`) on its own copy of one model
(the same initial weights), fed the same batches; a round runs one step of every arm, in a fresh
(seeded) order each round, and each figure is a median over rounds of per-round ratios. A step is
the Trainer's as its loop runs it: `training_step` (all of the method's passes), gradient
clipping, the optimizer's and the scheduler's steps, `zero_grad`; the batch's token count
(`get_batch_samples`) is taken before the clock starts.

The peers, each with the issue's ceiling of 1.02:
- NEFTune: `AdversarialHFTrainer(method="neftune")` against `Trainer` with
  `neftune_noise_alpha` (its hook switched on as `Trainer.train` does, `activate_neftune`), at
  one alpha. Both arms' realised noise is measured at the first step (`noise_norm`).
- FreeLB at K=3: the hook (`method="freelb"`) against `PlainFreeLBTrainer`, FreeLB's
  loop written out in plain PyTorch from the paper (Zhu et al. 2020, Algorithm 1) in a Trainer
  subclass, where FreeLB's reference code runs it (the Hugging Face example's loop). Same
  hyper-parameters and the same draws: the two compute the same parameter update
  (`same_update`, checked on the first batch before any timing).
Then every built-in method by name, on its defaults as `AdversarialHFTrainer` gives them, over a
clean `Trainer` step. Peak memory on CPU is the growth of peak RSS over the steps after the
warm-up, in a fresh one-thread process per arm (as `dialmat perf mat`), whose malloc is told to
give freed memory back at once so that RSS follows the live tensors; `--device cuda`: the CUDA
allocator's peak.

>>> [name for name, _ in ARMS][:3]
['clean', 'Trainer neftune', 'plain freelb']
"""

from __future__ import annotations

import copy
import ctypes
import math
import multiprocessing as mp
import statistics
import tempfile
import time
import warnings
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
import transformers
from torch import nn
from transformers import (
    BertConfig,
    BertForSequenceClassification,
    LlamaConfig,
    LlamaForCausalLM,
    Trainer,
    TrainingArguments,
)
from transformers.integrations.neftune import activate_neftune

from benchmarks.perf.mat import _bootstrap_median_ci, _status_mb, _sync
from encoders.progress import progress_bar
from mat.integrations.transformers import AdversarialHFTrainer
from mat.trainer import AdversarialTrainer

MODELS = ("causal-lm", "bert")
METHODS = ("moment", "random", "freelb", "pgd", "fgm", "smart", "r3f", "neftune")
TARGET = 1.02  # the ceiling on ours over the peer, time and memory
# The arms: (name, what builds it). "clean", the two peers' reference arms, then every method by
# name through AdversarialHFTrainer (freelb and neftune at the peers' settings: those rows are the
# peers' "ours").
ARMS: tuple[tuple[str, str], ...] = (
    ("clean", "trainer"),
    ("Trainer neftune", "trainer-neftune"),
    ("plain freelb", "plain-freelb"),
    *((m, "method") for m in METHODS),
)
PEERS = (  # (measurement, ours, the reference)
    (
        "NEFTune: AdversarialHFTrainer over Trainer(neftune_noise_alpha)",
        "neftune",
        "Trainer neftune",
    ),
    ("FreeLB K=3: the hook over a plain-PyTorch loop", "freelb", "plain freelb"),
)


@dataclass(frozen=True)
class HFPerfConfig:
    models: tuple[str, ...] = MODELS
    vocab: int = 1000
    d_model: int = 128
    layers: int = 2
    heads: int = 4
    seq_len: int = 64
    batch: int = 16
    rounds: int = 40  # each round times one step of every arm; medians over rounds are reported
    warmup: int = 2  # untimed steps per arm first (the first: the FreeLB and NEFTune checks)
    memory_steps: int = 4  # steps run for the peak-memory measurement, after the warm-up
    memory: bool = True  # also measure peak memory (CPU: one subprocess per arm)
    device: str = "cpu"
    threads: int | None = None  # CPU threads for torch; None keeps torch's default
    seed: int = 0
    # NEFTune's alpha: 1 keeps the noise (alpha / sqrt(3) per sample) under half of a random
    # tiny model's embedding norm (0.02 sqrt(L d)); the cost does not depend on it.
    neftune_alpha: float = 1.0
    # FreeLB's step, random start and ball (absolute; its MNLI run's adv-lr and init-mag, with
    # a ball so that the projection runs); K its paper's 3.
    freelb: tuple[tuple[str, float], ...] = (
        ("adv_lr", 0.04),
        ("init_mag", 0.08),
        ("max_norm", 0.1),
    )
    freelb_steps: int = 3


# `dialmat perf hf --quick`: seconds
SMOKE = dict(
    vocab=50, d_model=16, layers=1, heads=2, seq_len=8, batch=4, rounds=3, warmup=1, memory_steps=2
)


# -- the models and the data ----------------------------------------------------------------------


def tiny_model(kind: str, cfg: HFPerfConfig) -> nn.Module:
    """A from-config model (random weights, nothing downloaded), seeded by `cfg.seed`.

    >>> type(tiny_model("bert", HFPerfConfig(**SMOKE))).__name__
    'BertForSequenceClassification'
    """
    torch.manual_seed(cfg.seed)
    shape = dict(
        vocab_size=cfg.vocab,
        hidden_size=cfg.d_model,
        num_hidden_layers=cfg.layers,
        num_attention_heads=cfg.heads,
        intermediate_size=4 * cfg.d_model,
        max_position_embeddings=cfg.seq_len,
    )
    if kind == "causal-lm":
        return LlamaForCausalLM(LlamaConfig(**shape, num_key_value_heads=cfg.heads))
    if kind == "bert":
        return BertForSequenceClassification(BertConfig(**shape, num_labels=2))
    raise ValueError(f"unknown model {kind!r}; valid: {', '.join(MODELS)}")


def batches(kind: str, cfg: HFPerfConfig, n: int) -> list[dict[str, torch.Tensor]]:
    """n batches of uniform tokens: the causal LM's full rows (labels = inputs, as a packed
    corpus), BERT's padded to the length (a real length of L/2 to L) with a label of 2 classes."""
    g = torch.Generator().manual_seed(cfg.seed + 1)
    out = []
    for _ in range(n):
        ids = torch.randint(1, cfg.vocab, (cfg.batch, cfg.seq_len), generator=g)
        if kind == "causal-lm":
            mask = torch.ones_like(ids)
            out.append({"input_ids": ids, "attention_mask": mask, "labels": ids.clone()})
            continue
        real = torch.randint(cfg.seq_len // 2, cfg.seq_len + 1, (cfg.batch, 1), generator=g)
        mask = (torch.arange(cfg.seq_len) < real).long()
        labels = torch.randint(0, 2, (cfg.batch,), generator=g)
        out.append({"input_ids": ids * mask, "attention_mask": mask, "labels": labels})
    return out


# -- FreeLB written out ---------------------------------------------------------------------------


class PlainFreeLBTrainer(Trainer):
    """FreeLB's training step in plain PyTorch (Zhu et al. 2020, Algorithm 1), in a Trainer.

    delta starts as U(-1, 1) on the real positions times init_mag / sqrt(L d) per sample (L the
    sample's real length); each of the K passes runs the model on embeddings + delta,
    backpropagates loss / K (parameter gradients accumulate: their mean over the passes), and
    between passes delta takes a step of length adv_lr along its gradient normalised per sample
    (its Frobenius norm, at least 1e-8), then is projected onto the ball of radius max_norm (none
    when 0). The draws come from a generator of its own seeded with `freelb_seed`, so the same
    seed gives `AdversarialHFTrainer(method="freelb")`'s draws.
    """

    def __init__(
        self, *args: Any, freelb: dict[str, float], steps: int, freelb_seed: int, **kwargs: Any
    ) -> None:
        super().__init__(*args, **kwargs)
        self.adv_lr, self.init_mag = freelb["adv_lr"], freelb["init_mag"]
        self.max_norm, self.adv_steps = freelb.get("max_norm", 0.0), steps
        self.generator = torch.Generator().manual_seed(freelb_seed)

    def training_step(self, model, inputs, num_items_in_batch=None) -> torch.Tensor:
        model.train()
        inputs = self._prepare_inputs(inputs)
        ids = inputs.pop("input_ids")
        mask = inputs["attention_mask"].unsqueeze(-1).float()
        embed = model.get_input_embeddings()
        embeds = embed(ids)
        if self.init_mag > 0:
            noise = torch.rand(embeds.shape, generator=self.generator).mul_(2).sub_(1)
            delta = noise.to(embeds.device) * mask
            entries = mask.sum(dim=(1, 2), keepdim=True) * embeds.shape[-1]  # L d, real L
            delta = delta * (self.init_mag / entries.sqrt())
        else:
            delta = torch.zeros_like(embeds)
        divide = not (self.model_accepts_loss_kwargs and num_items_in_batch is not None)
        extra = {} if num_items_in_batch is None else {"num_items_in_batch": num_items_in_batch}
        total = 0.0
        for k in range(self.adv_steps):
            delta.requires_grad_()
            with self.compute_loss_context_manager():
                passed = {**inputs, "inputs_embeds": embeds + delta}
                loss = self.compute_loss(model, passed, **extra)
            if divide:  # as Trainer.training_step divides a loss not normalised over the window
                loss = loss / self.current_gradient_accumulation_steps
            (loss / self.adv_steps).backward()
            total += loss.detach() / self.adv_steps
            if k == self.adv_steps - 1:
                break
            grad = delta.grad.detach()
            size = torch.linalg.vector_norm(grad, dim=(1, 2), keepdim=True).clamp_min(1e-8)
            delta = delta.detach() + self.adv_lr * grad / size
            if self.max_norm > 0:
                norm = torch.linalg.vector_norm(delta, dim=(1, 2), keepdim=True)
                delta = delta * torch.where(norm > self.max_norm, self.max_norm / norm, 1.0)
            embeds = embed(ids)  # the backward freed the lookup's graph: look the tokens up again
        return total


# -- the arms -------------------------------------------------------------------------------------


class Arm:
    """One arm's Trainer on its own copy of the model; `step(batch)` is one optimizer step."""

    def __init__(
        self, name: str, build: str, cfg: HFPerfConfig, model: nn.Module, folder: str, steps: int
    ) -> None:
        self.name, self.build = name, build
        options = dict(
            output_dir=folder,
            report_to=[],
            use_cpu=cfg.device == "cpu",
            save_strategy="no",
            logging_strategy="no",
            disable_tqdm=True,
            seed=cfg.seed,
            per_device_train_batch_size=cfg.batch,
            max_steps=steps,
        )
        if build == "trainer-neftune":
            options["neftune_noise_alpha"] = cfg.neftune_alpha
        args = TrainingArguments(**options)
        model = copy.deepcopy(model)
        if build in ("trainer", "trainer-neftune"):
            self.trainer = Trainer(model=model, args=args)
            if build == "trainer-neftune":  # what Trainer.train does first
                activate_neftune(model, cfg.neftune_alpha, self.trainer.accelerator)
        elif build == "plain-freelb":
            self.trainer = PlainFreeLBTrainer(
                model=model,
                args=args,
                freelb=dict(cfg.freelb),
                steps=cfg.freelb_steps,
                freelb_seed=cfg.seed,
            )
        else:
            self.trainer = AdversarialHFTrainer(
                model=model, args=args, method=name, **_method_options(name, cfg)
            )
        self.trainer.create_optimizer_and_scheduler(num_training_steps=steps)
        self.trainer.current_gradient_accumulation_steps = 1  # what the loop sets per window

    @property
    def model(self) -> nn.Module:
        return self.trainer.model

    def schedule(self) -> str:
        """What the arm runs, in words: "clean", "noise", "ascent K=3", "smart, 1 probe"."""
        if self.build == "method":
            options = self.trainer.trainer_options
            return AdversarialTrainer(self.trainer.sites, **options).schedule.describe()
        if self.build == "plain-freelb":
            return f"ascent K={self.trainer.adv_steps}"
        return "noise" if self.build == "trainer-neftune" else "clean"

    def prepare(self, batch: dict[str, torch.Tensor]) -> tuple[dict, Any]:
        """The batch and its token count, as the Trainer's loop hands them to training_step."""
        samples, items = self.trainer.get_batch_samples(iter([batch]), 1, self.trainer.args.device)
        return samples[0], items

    def backward(self, batch: dict, items: Any) -> None:
        """The training step: every pass's forward and backward, gradients left in place."""
        self.trainer.training_step(self.model, batch, items)

    def finish(self) -> None:
        """The rest of the Trainer's step: clipping, the optimizer's and scheduler's steps."""
        trainer = self.trainer
        if trainer.args.max_grad_norm > 0:
            nn.utils.clip_grad_norm_(self.model.parameters(), trainer.args.max_grad_norm)
        trainer.optimizer.step()
        trainer.lr_scheduler.step()
        self.model.zero_grad()

    def step(self, batch: dict, items: Any) -> None:
        self.backward(batch, items)
        self.finish()


def _method_options(name: str, cfg: HFPerfConfig) -> dict[str, Any]:
    """freelb and neftune at the peers' settings; the others on AdversarialHFTrainer's defaults
    for a method given by name."""
    if name == "freelb":
        steps = {"steps": cfg.freelb_steps}
        return {"options": dict(cfg.freelb), "trainer_options": steps}
    if name == "neftune":
        return {"options": {"alpha": cfg.neftune_alpha}}
    return {}


def noise_norm(arm: Arm, batch: dict, items: Any) -> float:
    """The mean per-sample norm, over real positions, of what the embeddings gave beyond the bare
    lookup in one training step of `arm` (a hook registered after the noise's sees the sum)."""
    real = batch["attention_mask"].unsqueeze(-1).float()
    norms: list[float] = []

    def spy(module: nn.Module, args: Any, output: torch.Tensor) -> None:
        if module.training:
            added = (output - nn.functional.embedding(args[0], module.weight)).detach()
            added = added * real.to(added.device)
            norms.extend(torch.linalg.vector_norm(added.float(), dim=(1, 2)).tolist())

    handle = arm.model.get_input_embeddings().register_forward_hook(spy)
    try:
        arm.step(batch, items)
    finally:
        handle.remove()
    return statistics.mean(norms)


def same_update(hook: Arm, plain: Arm, batch: dict, items: Any) -> bool:
    """Whether the hook's and the plain loop's FreeLB give the same parameter gradients on this
    batch from the same weights (before either has stepped); both then take the step."""
    state = torch.get_rng_state()
    hook.backward(batch, items)
    torch.set_rng_state(state)  # the same dropout draws for the plain loop
    plain.backward(batch, items)
    pairs = zip(hook.model.parameters(), plain.model.parameters())
    same = all(
        a.grad is not None and b.grad is not None and torch.allclose(a.grad, b.grad, 1e-4, 1e-7)
        for a, b in pairs
    )
    hook.finish()
    plain.finish()
    return same


# -- the measurement ------------------------------------------------------------------------------


def run(cfg: HFPerfConfig = HFPerfConfig(), progress: bool = True) -> dict:
    """Measure every arm on every model of `cfg`; a JSON-ready dict."""
    if cfg.device.startswith("cuda") and not torch.cuda.is_available():
        raise RuntimeError(f"perf hf: device {cfg.device!r} asked for, but CUDA is not available")
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    models = {kind: measure(kind, cfg, progress) for kind in cfg.models}
    return {
        "suite": "hf",
        "config": asdict(cfg),
        "device": _device_name(cfg.device),
        "torch": torch.__version__,
        "transformers": transformers.__version__,
        "threads": torch.get_num_threads(),
        "models": models,
    }


def measure(kind: str, cfg: HFPerfConfig, progress: bool = True) -> dict:
    """One model's arms: step times interleaved round by round, then peak memory."""
    data = batches(kind, cfg, cfg.warmup + cfg.rounds)
    base = tiny_model(kind, cfg)
    with tempfile.TemporaryDirectory() as folder, warnings.catch_warnings():
        # A random tiny model's embeddings are small next to the sizes a method is given (the
        # cost does not depend on them): AdversarialHFTrainer's warning about a large one is moot.
        warnings.filterwarnings("ignore", message="AdversarialHFTrainer: site")
        arms = {n: Arm(n, b, cfg, base, folder, len(data)) for n, b in ARMS}
        names = list(arms)
        prepared = {n: [arm.prepare(b) for b in data] for n, arm in arms.items()}
        # The first warm-up step is the checks': the two FreeLBs from the same weights, and each
        # NEFTune arm's realised noise.
        same = same_update(arms["freelb"], arms["plain freelb"], *prepared["freelb"][0])
        noise = {n: noise_norm(arms[n], *prepared[n][0]) for n in ("Trainer neftune", "neftune")}
        for name, arm in arms.items():
            if name not in ("freelb", "plain freelb", "Trainer neftune", "neftune"):
                arm.step(*prepared[name][0])
        for i in range(1, cfg.warmup):
            for name in names:
                arms[name].step(*prepared[name][i])
        times: dict[str, list[float]] = {n: [] for n in names}
        rounds = range(cfg.warmup, cfg.warmup + cfg.rounds)
        bar = progress_bar(rounds, desc=f"perf hf {kind}", unit="round", disable=not progress)
        order = np.random.default_rng(cfg.seed)
        for r in bar:
            # A fresh order every round: no arm always runs first, on a cold cache, or after the
            # same neighbour (what a step leaves in the allocator moves the next one's time).
            for name in order.permutation(names):
                _sync(cfg.device)
                start = time.perf_counter()
                arms[name].step(*prepared[name][r])
                _sync(cfg.device)
                times[name].append(time.perf_counter() - start)
        schedules = {n: arm.schedule() for n, arm in arms.items()}
        if not cfg.memory:
            memory: dict[str, float | None] = {n: None for n in names}
        elif cfg.device.startswith("cuda"):
            memory = {n: _cuda_peak_mb(arms[n], prepared[n], cfg) for n in names}
        else:
            memory = dict(zip(names, _cpu_peaks_mb(kind, cfg)))
    rows = []
    for name, build in ARMS:
        ratio, ci = _paired(times[name], times["clean"])
        rows.append(
            {
                "arm": name,
                "trainer": type(arms[name].trainer).__name__,
                "method": name if build == "method" else None,
                "schedule": schedules[name],
                "ms_per_step": statistics.median(times[name]) * 1e3,
                "ratio": ratio,
                "ratio_ci95": ci,
                "peak_mb": memory[name],
                "memory_ratio": _over(memory[name], memory["clean"]),
            }
        )
    peers = []
    for measurement, ours, theirs in PEERS:
        ratio, ci = _paired(times[ours], times[theirs])
        mem = _over(memory[ours], memory[theirs])
        peers.append(
            {
                "measurement": measurement,
                "ours": ours,
                "reference": theirs,
                "ms_ours": statistics.median(times[ours]) * 1e3,
                "ms_reference": statistics.median(times[theirs]) * 1e3,
                "ratio": ratio,
                "ratio_ci95": ci,
                "memory_ratio": mem,
                "target": TARGET,
                "met": ratio <= TARGET,
                "memory_met": None if mem is None else mem <= TARGET,
            }
        )
    real = float(data[0]["attention_mask"].float().mean())
    return {
        "model": type(base).__name__,
        "params_m": sum(p.numel() for p in base.parameters()) / 1e6,
        "rows": rows,
        "peers": peers,
        "same_update": same,
        "noise_norm": noise,
        # U(-m, m) on L d entries, m = alpha / sqrt(L d): a sample's squared norm is about
        # alpha^2 / 3 over all its entries, the real share of it over the real ones.
        "noise_expected": cfg.neftune_alpha * math.sqrt(real / 3),
        "seconds_per_round": times,  # raw per-round step times, for anyone re-analysing
    }


def _paired(ours: list[float], theirs: list[float]) -> tuple[float, list[float]]:
    """The median of per-round ratios, and its bootstrap 95% interval: a round times every arm
    within seconds, so load that comes and goes on a shared machine cancels out of each pair."""
    ratios = np.array(ours) / np.array(theirs)
    return float(np.median(ratios)), list(_bootstrap_median_ci(ratios))


def _over(a: float | None, b: float | None) -> float | None:
    return None if a is None or not b else a / b


def _cpu_peaks_mb(kind: str, cfg: HFPerfConfig) -> list[float]:
    """Peak resident memory growth over each arm's steps, each in a fresh process forked from a
    server that imported this module (torch, transformers) once, two at a time."""
    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload([__name__, "torch._dynamo"])  # optimizers import dynamo: 2 s
    with ctx.Pool(2, maxtasksperchild=1) as pool:
        jobs = [(kind, cfg, name, build) for name, build in ARMS]
        return pool.starmap(_cpu_peak_worker, jobs, chunksize=1)


def _cpu_peak_worker(kind: str, cfg: HFPerfConfig, name: str, build: str) -> float:
    torch.set_num_threads(1)  # two workers share the cores; threads move no tensor's size
    _return_freed_memory()
    data = batches(kind, cfg, cfg.warmup + cfg.memory_steps)
    with tempfile.TemporaryDirectory() as folder, warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="AdversarialHFTrainer: site")
        arm = Arm(name, build, cfg, tiny_model(kind, cfg), folder, len(data))
        prepared = [arm.prepare(b) for b in data]
        for batch, items in prepared[: cfg.warmup]:  # lazy imports, the optimizer's state
            arm.step(batch, items)
        # Reset the peak to the current size (Linux >= 4.0): the model, the optimizer's state and
        # what the process inherited are not the steps'.
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        before = _status_mb("VmRSS")
        for batch, items in prepared[cfg.warmup :]:
            arm.step(batch, items)
        return max(_status_mb("VmHWM") - before, 0.0)


def _return_freed_memory() -> None:
    """Make glibc's malloc give freed memory back at once: blocks of 64 KiB and more mapped on
    their own and unmapped when freed, the heap's top trimmed, so RSS follows the live tensors.
    (By default it keeps freed memory for reuse, and one step's peak hides in what the warm-up
    left: the ascent rows of `dialmat perf mat` measure 1.2-1.3x clean in one run, 1.00 in
    another.) Nothing where the C library is not glibc."""
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return
    m_trim_threshold, m_mmap_threshold = -1, -3  # glibc's <malloc.h>
    libc.mallopt(m_mmap_threshold, 64 * 1024)
    libc.mallopt(m_trim_threshold, 0)


def _cuda_peak_mb(arm: Arm, prepared: list, cfg: HFPerfConfig) -> float:
    _sync(cfg.device)
    torch.cuda.reset_peak_memory_stats(cfg.device)
    base = torch.cuda.memory_allocated(cfg.device)
    for batch, items in prepared[: cfg.memory_steps]:
        arm.step(batch, items)
    _sync(cfg.device)
    return (torch.cuda.max_memory_allocated(cfg.device) - base) / 2**20


def _device_name(device: str) -> str:
    if device.startswith("cuda"):
        return torch.cuda.get_device_name(device)
    return f"cpu ({torch.get_num_threads()} threads)"


# -- the command ----------------------------------------------------------------------------------


# -- the table ------------------------------------------------------------------------------------


def format_table(result: dict) -> str:
    cfg = result["config"]
    memory_note = (
        "max_memory_allocated above the resident model"
        if cfg["device"].startswith("cuda")
        else "growth of peak RSS over the steps after the warm-up, in a fresh one-thread "
        "process per arm whose malloc returns what is freed"
    )
    lines = [
        f"Inside the Hugging Face Trainer, side by side with its peers: on {result['device']}, "
        f"torch {result['torch']}, transformers {result['transformers']}",
        f"x: median over {cfg['rounds']} rounds of per-round ratios (a round times one Trainer "
        f"step of every arm on the same batch), bootstrap 95% CI; peak memory: {memory_note}",
    ]
    for kind in cfg["models"]:  # in the config's order (a JSON written sorted has its own)
        m = result["models"][kind]
        lines += [
            "",
            f"{kind}: {m['model']} ({m['params_m']:.2f}M parameters: {cfg['layers']} layers, "
            f"d={cfg['d_model']}, vocab {cfg['vocab']}), batch {cfg['batch']} x "
            f"{cfg['seq_len']} tokens",
            f"{'peer: ours over theirs':<64} {'ours ms':>8} {'theirs':>8} {'x':>5} "
            f"{'95% CI':>14} {'mem x':>6} {'target':>7} {'met: time, memory':>18}",
        ]
        for p in m["peers"]:
            mem = "-" if p["memory_ratio"] is None else f"{p['memory_ratio']:.2f}"
            ci = "[{:.2f}, {:.2f}]".format(*p["ratio_ci95"])
            met = f"{_yes(p['met'])}, {_yes(p['memory_met'])}"
            lines.append(
                f"{p['measurement']:<64} {p['ms_ours']:>8.2f} {p['ms_reference']:>8.2f} "
                f"{p['ratio']:>5.2f} {ci:>14} {mem:>6} {'<=' + format(p['target'], '.2f'):>7} "
                f"{met:>18}"
            )
        noise = m["noise_norm"]
        lines += [
            f"FreeLB: the same parameter update from both: {_yes(m['same_update'])}; NEFTune's "
            f"noise per sample: Trainer {noise['Trainer neftune']:.3f}, ours "
            f"{noise['neftune']:.3f} (expected {m['noise_expected']:.3f})",
            "",
            f"{'arm':<16} {'trainer':<20} {'schedule':<14} {'ms/step':>9} {'x clean':>8} "
            f"{'95% CI':>14} {'peak MB':>8} {'x clean':>8}",
        ]
        for r in m["rows"]:
            mem = "-" if r["peak_mb"] is None else f"{r['peak_mb']:.1f}"
            mem_ratio = "-" if r["memory_ratio"] is None else f"{r['memory_ratio']:.2f}"
            ci = "[{:.2f}, {:.2f}]".format(*r["ratio_ci95"])
            lines.append(
                f"{r['arm']:<16} {r['trainer']:<20} {r['schedule']:<14} {r['ms_per_step']:>9.2f} "
                f"{r['ratio']:>8.2f} {ci:>14} {mem:>8} {mem_ratio:>8}"
            )
    return "\n".join(lines)


def _yes(value: bool | None) -> str:
    return "-" if value is None else ("yes" if value else "NO")
