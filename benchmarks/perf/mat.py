"""What each adversarial method costs: step time and peak memory against a clean step.

Every row runs in one process on an identical copy of one small transformer, interleaved round by
round so drifts in machine load hit every row alike; each figure is a median over rounds. The
rows are MAT's free mode and ascent K=2 and K=3 (with the issue's targets), then every other
built-in method of `mat` on its own default schedule (`AdversarialTrainer({"tok": pert})`).
Forward and backward passes are counted, not assumed: hooks on the transformer count one step.
"""

from __future__ import annotations

import multiprocessing as mp
import statistics
import time
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

import mat
from encoders.progress import progress_bar


@dataclass(frozen=True)
class MatPerfConfig:
    vocab: int = 1000
    d_model: int = 128
    layers: int = 2
    heads: int = 4
    seq_len: int = 64
    batch: int = 32
    classes: int = 10
    rounds: int = 40  # each round times one step of every mode; medians over rounds are reported
    memory_steps: int = 5  # steps run for the peak-memory measurement
    warmup: int = 2  # untimed steps per mode first (allocator, thread pools)
    memory: bool = True  # also measure peak memory (CPU: one subprocess per mode)
    device: str = "cpu"
    threads: int | None = None  # CPU threads for torch; None keeps torch's default
    seed: int = 0


@dataclass(frozen=True)
class Mode:
    """One row: a method on the embeddings' output and how the trainer runs it.

    >>> Mode("fgm", "fgm", {"eps": 1.0}).trainer  # {}: the method's own schedule
    {}
    """

    # the row's name ("mode" in the JSON; MAT's rows keep the names the performance guide cites)
    name: str
    method: str | None = None  # a registered perturbation; None is a clean step
    config: dict[str, Any] = field(default_factory=dict)  # the method's options
    trainer: dict[str, Any] = field(default_factory=dict)  # AdversarialTrainer's steps and mode
    target: float | None = None  # the issue's ceiling on the time ratio (MAT's modes only)


MAT_ASCENT = {"eps": 1.0, "step_size": 0.5}
MAT_MODES = (
    Mode("clean"),
    Mode(
        "free",
        "moment",
        {"eps": 1.0, "step_size": 0.1, "granularity": "universal"},
        {"mode": "free"},
        1.10,
    ),
    Mode("ascent K=2", "moment", MAT_ASCENT, {"steps": 2, "mode": "ascent"}, 1.05 * 2),
    Mode("ascent K=3", "moment", MAT_ASCENT, {"steps": 3, "mode": "ascent"}, 1.05 * 3),
)
# The other built-ins, in this order, at absolute radii near MAT's eps = 1 per sample (the
# embeddings are N(0, 1), so a sample's norm is sqrt(L * d), about 90 at the full size). The cost
# does not depend on them; sizes like these keep every step's losses and gradients finite.
METHOD_CONFIGS: dict[str, dict[str, Any]] = {
    "freelb": {"adv_lr": 0.5, "init_mag": 0.5, "max_norm": 1.0},
    "pgd": {"eps": 1.0, "step_size": 0.5},
    "fgm": {"eps": 1.0},  # one step of length eps
    "random": {"eps": 1.0, "step_size": 0.5},  # MAT's norms, random directions
    "smart": {"eps": 1.0, "norm_p": "l2", "granularity": "sample"},
    "r3f": {"eps": 0.02},  # U(-0.02, 0.02) per entry: a sample's norm about 1 at 64 x 128
    "neftune": {"alpha": 1.7},  # a sample's noise norm is about alpha / sqrt(3), so 1
}


def modes() -> tuple[Mode, ...]:
    """The clean step and MAT's three modes, then every other built-in method (a new built-in
    appears with its default config); plugins' methods are left out.

    >>> [m.name for m in modes()][:5]
    ['clean', 'free', 'ascent K=2', 'ascent K=3', 'freelb']
    """
    names = mat.list_perturbations()
    builtin = [n for n in names if mat.get_method(n).source == "mat" and n != "moment"]
    order = [n for n in METHOD_CONFIGS if n in builtin] + [
        n for n in builtin if n not in METHOD_CONFIGS
    ]
    return MAT_MODES + tuple(Mode(n, n, METHOD_CONFIGS.get(n, {})) for n in order)


class TinyTransformer(nn.Module):
    def __init__(self, cfg: MatPerfConfig):
        super().__init__()
        self.embed = nn.Embedding(cfg.vocab, cfg.d_model)
        layer = nn.TransformerEncoderLayer(
            cfg.d_model, cfg.heads, 4 * cfg.d_model, dropout=0.1, batch_first=True
        )
        self.encoder = nn.TransformerEncoder(layer, cfg.layers, enable_nested_tensor=False)
        self.head = nn.Linear(cfg.d_model, cfg.classes)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        return self.head(self.encoder(self.embed(tokens)).mean(dim=1))


class Runner:
    """One mode's model, optimizer and (for a method) trainer; `step()` is one training step."""

    def __init__(self, cfg: MatPerfConfig, mode: Mode):
        torch.manual_seed(cfg.seed)
        self.model = TinyTransformer(cfg).to(cfg.device)
        self.opt = torch.optim.AdamW(self.model.parameters(), lr=1e-3)
        g = torch.Generator().manual_seed(cfg.seed + 1)
        self.tokens = torch.randint(0, cfg.vocab, (cfg.batch, cfg.seq_len), generator=g).to(
            cfg.device
        )
        self.labels = torch.randint(0, cfg.classes, (cfg.batch,), generator=g).to(cfg.device)
        self.trainer = None
        if mode.method is not None:
            pert = mat.create_perturbation(
                mode.method, self.model.embed, seed=cfg.seed, **mode.config
            )
            self.trainer = mat.AdversarialTrainer({"tok": pert}, **mode.trainer)

    def closure(self) -> tuple[torch.Tensor, torch.Tensor]:
        # (loss, logits) for every method: SMART and R3F compare with the clean logits, the
        # others ignore them.
        logits = self.model(self.tokens)
        return F.cross_entropy(logits, self.labels), logits

    def step(self) -> None:
        if self.trainer is None:
            self.closure()[0].backward()
        else:
            self.trainer.step(self.closure)
        self.opt.step()
        self.opt.zero_grad(set_to_none=True)

    def schedule(self) -> str:
        """What the trainer runs, in words: "ascent K=3", "free", "smart, 1 probe", "r3f"."""
        return "clean" if self.trainer is None else self.trainer.schedule.describe()

    def count_passes(self) -> tuple[int, int]:
        """(forwards, backwards) through the transformer in one step, counted by hooks: a
        backward is a gradient reaching its output, so SMART's probe (a gradient for delta
        alone) counts, and one backward call through two forwards' graphs counts twice."""
        counts = {"forward": 0, "backward": 0}

        def backward_hook(grad: torch.Tensor) -> None:
            counts["backward"] += 1

        def forward_hook(module: nn.Module, args: Any, output: torch.Tensor) -> None:
            counts["forward"] += 1
            if output.requires_grad:
                output.register_hook(backward_hook)

        handle = self.model.encoder.register_forward_hook(forward_hook)
        try:
            self.step()
        finally:
            handle.remove()
        return counts["forward"], counts["backward"]


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def _cpu_peaks_mb(cfg: MatPerfConfig, all_modes: tuple[Mode, ...]) -> list[float]:
    """Peak resident memory growth over each mode's steps, each in a fresh process, two at a
    time (sharing the cores slows them but moves no one's peak)."""
    # Each worker forks from a server that imported torch once and ran nothing (no thread pool
    # yet, so forking is safe): eleven fresh processes cost one torch import, not eleven.
    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload([__name__, "torch._dynamo"])  # optimizers import dynamo: 2 s
    with ctx.Pool(2, maxtasksperchild=1) as pool:
        return pool.starmap(_cpu_peak_worker, [(cfg, m) for m in all_modes], chunksize=1)


def _status_mb(field: str) -> float:
    """A /proc/self/status field (VmRSS, VmHWM: kB), in MB."""
    with open("/proc/self/status") as f:
        line = next(line for line in f if line.startswith(f"{field}:"))
    return int(line.split()[1]) / 1024


def _cpu_peak_worker(cfg: MatPerfConfig, mode: Mode) -> float:
    # One thread each (two workers run at once): threads change a step's time, not the
    # tensors it holds, and spinning thread pools of two processes on two cores crawl.
    torch.set_num_threads(1)
    runner = Runner(cfg, mode)
    # Reset the peak to the current size (Linux >= 4.0): what a forked process inherited from
    # its parent is not this mode's.
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")
    before = _status_mb("VmRSS")
    for _ in range(cfg.warmup + cfg.memory_steps):
        runner.step()
    return max(_status_mb("VmHWM") - before, 0.0)


def _cuda_peak_mb(runner: Runner, cfg: MatPerfConfig) -> float:
    _sync(cfg.device)
    torch.cuda.reset_peak_memory_stats(cfg.device)
    base = torch.cuda.memory_allocated(cfg.device)
    for _ in range(cfg.memory_steps):
        runner.step()
    _sync(cfg.device)
    return (torch.cuda.max_memory_allocated(cfg.device) - base) / 2**20


def run(cfg: MatPerfConfig = MatPerfConfig(), progress: bool = True) -> dict:
    """Measure every mode; returns a JSON-ready dict with one row per mode."""
    if cfg.device.startswith("cuda") and not torch.cuda.is_available():
        raise RuntimeError(f"perf mat: device {cfg.device!r} asked for, but CUDA is not available")
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    all_modes = modes()
    runners = {m.name: Runner(cfg, m) for m in all_modes}
    for runner in runners.values():
        for _ in range(cfg.warmup):
            runner.step()
    passes = {name: runner.count_passes() for name, runner in runners.items()}
    times: dict[str, list[float]] = {name: [] for name in runners}
    names = list(runners)
    for r in progress_bar(range(cfg.rounds), desc="perf mat", unit="round", disable=not progress):
        # Rotate who goes first, so no mode always runs on a cold or a warm cache.
        for name in names[r % len(names) :] + names[: r % len(names)]:
            runner = runners[name]
            _sync(cfg.device)
            start = time.perf_counter()
            runner.step()
            _sync(cfg.device)
            times[name].append(time.perf_counter() - start)
    memory: dict[str, float | None] = {name: None for name in runners}
    if cfg.memory:
        if cfg.device.startswith("cuda"):
            memory = {name: _cuda_peak_mb(runners[name], cfg) for name in names}
        else:
            memory = dict(zip(names, _cpu_peaks_mb(cfg, all_modes)))
    rows = []
    for mode in all_modes:
        name = mode.name
        # The ratio is the median of per-round ratios: a round times every mode within seconds,
        # so load that comes and goes on a shared machine cancels out of each pair.
        ratios = np.array(times[name]) / np.array(times["clean"])
        ratio = float(np.median(ratios))
        low, high = _bootstrap_median_ci(ratios)
        mem = memory[name]
        rows.append(
            {
                "mode": name,
                "method": mode.method,
                "schedule": runners[name].schedule(),
                "config": mode.config,
                "forward": passes[name][0],
                "backward": passes[name][1],
                "ms_per_step": statistics.median(times[name]) * 1e3,
                "ratio": ratio,
                "ratio_ci95": [low, high],
                "target": mode.target,
                "met": None if mode.target is None else ratio <= mode.target,
                "peak_mb": mem,
                "memory_ratio": None
                if mem is None or not memory["clean"]
                else mem / memory["clean"],
            }
        )
    return {
        "suite": "mat",
        "config": asdict(cfg),
        "device": _device_name(cfg.device),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "seconds_per_round": times,  # raw per-round step times, for anyone re-analysing
        "rows": rows,
    }


def _bootstrap_median_ci(x: np.ndarray, reps: int = 2000, seed: int = 0) -> tuple[float, float]:
    """95% percentile-bootstrap interval of the median of x."""
    rng = np.random.default_rng(seed)
    medians = np.median(rng.choice(x, size=(reps, len(x)), replace=True), axis=1)
    return float(np.percentile(medians, 2.5)), float(np.percentile(medians, 97.5))


def _device_name(device: str) -> str:
    if device.startswith("cuda"):
        return torch.cuda.get_device_name(device)
    return f"cpu ({torch.get_num_threads()} threads)"


def format_table(result: dict) -> str:
    cfg = result["config"]
    memory_note = (
        "peak memory: growth of peak RSS over the steps, a fresh one-thread process per mode"
        if not cfg["device"].startswith("cuda")
        else "peak memory: max_memory_allocated above the resident model"
    )
    model = (
        f"{cfg['layers']}-layer transformer, d={cfg['d_model']}, "
        f"batch {cfg['batch']} x {cfg['seq_len']} tokens"
    )
    header = (
        f"{'method':<8} {'schedule':<14} {'fwd':>3} {'bwd':>3} {'ms/step':>9} {'x clean':>8} "
        f"{'95% CI':>15} {'target':>7} {'met':>4} {'peak MB':>8} {'x clean':>8}"
    )
    lines: list[str] = [
        f"Adversarial training overhead: {model}, on {result['device']}, torch {result['torch']}",
        f"x clean: median over {cfg['rounds']} rounds of per-round ratios (a round times one "
        f"step of every mode), with a bootstrap 95% CI; {memory_note}",
        "fwd/bwd: passes through the transformer per step, counted; a bwd is a gradient "
        "through it (SMART's probe: for delta alone; SMART's and R3F's one backward call "
        "runs through two forwards)",
        "",
        header,
    ]
    for r in result["rows"]:
        target = "-" if r["target"] is None else f"<={r['target']:.2f}"
        met = "-" if r["met"] is None else ("yes" if r["met"] else "NO")
        mem = "-" if r["peak_mb"] is None else f"{r['peak_mb']:.1f}"
        mem_ratio = "-" if r["memory_ratio"] is None else f"{r['memory_ratio']:.2f}"
        ci = "[{:.2f}, {:.2f}]".format(*r["ratio_ci95"])
        lines.append(
            f"{r['method'] or '-':<8} {r['schedule']:<14} {r['forward']:>3} {r['backward']:>3} "
            f"{r['ms_per_step']:>9.2f} {r['ratio']:>8.2f} {ci:>15} {target:>7} {met:>4} "
            f"{mem:>8} {mem_ratio:>8}"
        )
    return "\n".join(lines)
