"""What MAT costs: step time and peak memory of free and ascent mode against a clean step.

All modes run in one process on identical copies of one small transformer, interleaved round by
round so drifts in machine load hit every mode alike; each figure is a median over rounds.
"""

from __future__ import annotations

import multiprocessing as mp
import resource
import statistics
import time
from dataclasses import asdict, dataclass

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


# (name, passes, target ratio over a clean step); the targets are the issue's.
MODES = (
    ("clean", 1, None),
    ("free", 1, 1.10),
    ("ascent K=2", 2, 1.05 * 2),
    ("ascent K=3", 3, 1.05 * 3),
)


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
    """One mode's model, optimizer and (for MAT modes) trainer; `step()` is one training step."""

    def __init__(self, cfg: MatPerfConfig, mode: str, passes: int):
        torch.manual_seed(cfg.seed)
        self.model = TinyTransformer(cfg).to(cfg.device)
        self.opt = torch.optim.AdamW(self.model.parameters(), lr=1e-3)
        g = torch.Generator().manual_seed(cfg.seed + 1)
        self.tokens = torch.randint(0, cfg.vocab, (cfg.batch, cfg.seq_len), generator=g).to(
            cfg.device
        )
        self.labels = torch.randint(0, cfg.classes, (cfg.batch,), generator=g).to(cfg.device)
        self.trainer = None
        if mode == "free":
            pert = mat.MomentPerturbation(
                self.model.embed, eps=1.0, step_size=0.1, granularity="universal"
            )
            self.trainer = mat.AdversarialTrainer({"tok": pert}, mode="free")
        elif mode.startswith("ascent"):
            pert = mat.MomentPerturbation(self.model.embed, eps=1.0, step_size=0.5)
            self.trainer = mat.AdversarialTrainer({"tok": pert}, steps=passes, mode="ascent")

    def loss(self) -> torch.Tensor:
        return F.cross_entropy(self.model(self.tokens), self.labels)

    def step(self) -> None:
        if self.trainer is None:
            self.loss().backward()
        else:
            self.trainer.step(self.loss)
        self.opt.step()
        self.opt.zero_grad(set_to_none=True)


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def _cpu_peak_mb(cfg: MatPerfConfig, mode: str, passes: int) -> float:
    """Peak resident memory growth over the training steps, in a fresh process for this mode."""
    ctx = mp.get_context("spawn")
    with ctx.Pool(1) as pool:
        return pool.apply(_cpu_peak_worker, (cfg, mode, passes))


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        pages = int(f.read().split()[1])
    return pages * resource.getpagesize() / 2**20


def _cpu_peak_worker(cfg: MatPerfConfig, mode: str, passes: int) -> float:
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    runner = Runner(cfg, mode, passes)
    before = _rss_mb()
    for _ in range(cfg.warmup + cfg.memory_steps):
        runner.step()
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux
    return max(peak - before, 0.0)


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
    runners = {name: Runner(cfg, name, passes) for name, passes, _ in MODES}
    for runner in runners.values():
        for _ in range(cfg.warmup):
            runner.step()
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
        for name, passes, _ in MODES:
            if cfg.device.startswith("cuda"):
                memory[name] = _cuda_peak_mb(runners[name], cfg)
            else:
                memory[name] = _cpu_peak_mb(cfg, name, passes)
    rows = []
    for name, passes, target in MODES:
        # The ratio is the median of per-round ratios: a round times every mode within a second,
        # so load that comes and goes on a shared machine cancels out of each pair.
        ratios = np.array(times[name]) / np.array(times["clean"])
        ratio = float(np.median(ratios))
        low, high = _bootstrap_median_ci(ratios)
        mem = memory[name]
        rows.append(
            {
                "mode": name,
                "passes": passes,
                "ms_per_step": statistics.median(times[name]) * 1e3,
                "ratio": ratio,
                "ratio_ci95": [low, high],
                "target": target,
                "met": None if target is None else ratio <= target,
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
        "peak memory: growth of peak RSS over the steps, one fresh process per mode"
        if not cfg["device"].startswith("cuda")
        else "peak memory: max_memory_allocated above the resident model"
    )
    model = (
        f"{cfg['layers']}-layer transformer, d={cfg['d_model']}, "
        f"batch {cfg['batch']} x {cfg['seq_len']} tokens"
    )
    header = (
        f"{'mode':<12} {'passes':>6} {'ms/step':>9} {'x clean':>8} {'95% CI':>13} "
        f"{'target':>8} {'met':>4} "
        f"{'peak MB':>8} {'x clean':>8}"
    )
    lines: list[str] = [
        f"MAT overhead: {model}, on {result['device']}, torch {result['torch']}",
        f"x clean: median over {cfg['rounds']} rounds of per-round ratios (a round times one "
        f"step of every mode), with a bootstrap 95% CI; {memory_note}",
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
            f"{r['mode']:<12} {r['passes']:>6} {r['ms_per_step']:>9.2f} {r['ratio']:>8.2f} "
            f"{ci:>13} {target:>8} {met:>4} {mem:>8} {mem_ratio:>8}"
        )
    return "\n".join(lines)
