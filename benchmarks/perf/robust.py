"""What each adversarial method buys: accuracy under L2 PGD in embedding space (not a timing).

The task: `signal` of the `vocab` tokens carry a hidden N(0, 1) weight, the rest none, and a
sequence of uniform tokens is labelled 1 when its weights sum above 0. The model: embeddings,
a per-position MLP, the mean over positions, logits (`BagClassifier`), trained from scratch.
Clean training fits the task well (about 0.95 on held-out data), but many sums sit near 0 and
the filler tokens' embeddings swell r, the norm the relative ball is measured in, so a delta of
a few percent of r flips many predictions.

Arms: clean training, and each method of `METHODS` on its own schedule at `budget=eps,
radius="relative"` (its defaults otherwise). Seed s gives every arm the same data (train,
validation and test sets drawn from s), the same initial weights, the same batch order and the
same number of Adam steps. Each trained model is attacked on its seed's test set by
`mat.attack.robust_accuracy`: L2 PGD on the embeddings' output, relative radius, `attack_steps`
steps of the attack's default size, no random start, at radii 0 (clean), eps/2, eps and 2 eps.

The budget rule (only clean training and the validation sets enter it, so it favours no method
and never sees a test set): eps is the smallest radius of `eps_grid` at which clean training's
validation accuracy under the same attack, averaged over seeds, is at least `drop` below its
clean validation accuracy (the largest radius if none is). `eps=` fixes eps instead.

Statistics: a paired difference, arm - reference, is taken test sample by test sample within a
seed. Its estimate is the mean over seeds of each seed's mean difference; its 95% interval is
the two-level percentile bootstrap of `benchmarks.stats.paired` (the seeds with replacement,
then the test samples with replacement within each drawn seed) from a generator seeded by
`bootstrap_seed`. The references are clean training and the random control (MAT's norms along
random directions: does the adversarial direction matter, or would any noise of that size do?).

>>> cfg = RobustConfig(seeds=2, steps=8)  # `dialmat perf robust --quick` runs SMOKE["robust"]
>>> ("clean", *cfg.methods)[:3], cfg.eps_grid
(('clean', 'moment', 'freelb'), (0.025, 0.05, 0.1, 0.2))
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

import mat
from benchmarks.stats.paired import two_level_means
from encoders.progress import progress_bar

METHODS = ("moment", "freelb", "pgd", "fgm", "smart", "r3f", "neftune", "random")
REFERENCES = ("clean", "random")  # every arm is compared with each (the random: methods only)


@dataclass(frozen=True)
class RobustConfig:
    seeds: int = 5  # paired seeds 0..seeds-1
    vocab: int = 64
    signal: int = 32  # tokens with a weight; the other vocab - signal are filler
    seq_len: int = 16
    d_model: int = 16
    hidden: int = 32  # the per-position MLP's width
    train: int = 2000  # sequences per seed: ~10 epochs of batch 64 in 300 steps
    val: int = 1000  # per seed: the budget rule's, never a test set
    test: int = 1000  # per seed: what the table reports
    batch: int = 64
    steps: int = 300  # Adam steps, the same for every arm
    lr: float = 3e-3
    eps: float | None = None  # the training radius, relative; None: the rule picks it
    eps_grid: tuple[float, ...] = (0.025, 0.05, 0.1, 0.2)  # where the rule looks
    drop: float = 0.25  # the rule's visible effect: clean training loses this much under attack
    attack_steps: int = 20  # PGD steps, of the attack's default size 2.5 * radius / steps
    methods: tuple[str, ...] = METHODS
    resamples: int = 5000  # bootstrap resamples per interval
    bootstrap_seed: int = 0
    task_seed: int = 0  # the hidden token weights: one task; each seed draws its own sequences
    device: str = "cpu"


class BagClassifier(nn.Module):
    """Embeddings, a per-position MLP, the mean over positions, logits for 2 classes.

    >>> BagClassifier(RobustConfig())(torch.zeros(3, 16, dtype=torch.long)).shape
    torch.Size([3, 2])
    """

    def __init__(self, cfg: RobustConfig):
        super().__init__()
        self.emb = nn.Embedding(cfg.vocab, cfg.d_model)
        self.mlp = nn.Sequential(nn.Linear(cfg.d_model, cfg.hidden), nn.ReLU())
        self.head = nn.Linear(cfg.hidden, 2)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        return self.head(self.mlp(self.emb(tokens)).mean(dim=1))


def token_weights(cfg: RobustConfig) -> torch.Tensor:
    """The task: N(0, 1) weights on `signal` tokens chosen at random, 0 on the filler."""
    g = torch.Generator().manual_seed(cfg.task_seed)
    weights = torch.zeros(cfg.vocab)
    chosen = torch.randperm(cfg.vocab, generator=g)[: cfg.signal]
    weights[chosen] = torch.randn(cfg.signal, generator=g)
    return weights


def sample(weights: torch.Tensor, n: int, seq_len: int, g: torch.Generator):
    """(tokens (n, seq_len), labels (n,)): uniform tokens, label 1 where their weights sum > 0
    (a tie has probability 0: the weights are continuous, and an all-filler sequence is 0).

    >>> w = torch.tensor([1.0, -2.0, 0.0])
    >>> tokens, labels = sample(w, 5, 3, torch.Generator().manual_seed(0))
    >>> bool((labels == (w[tokens].sum(1) > 0).long()).all())
    True
    """
    tokens = torch.randint(0, len(weights), (n, seq_len), generator=g)
    return tokens, (weights[tokens].sum(dim=1) > 0).long()


def splits(cfg: RobustConfig, weights: torch.Tensor, seed: int) -> dict[str, tuple]:
    """Seed `seed`'s train, validation and test sets: successive draws of one generator."""
    g = torch.Generator().manual_seed(seed)
    return {
        name: tuple(t.to(cfg.device) for t in sample(weights, n, cfg.seq_len, g))
        for name, n in (("train", cfg.train), ("val", cfg.val), ("test", cfg.test))
    }


def train(cfg: RobustConfig, data: dict, seed: int, method: str | None, eps: float):
    """One arm on one seed: a fresh model (init from `seed`) after `cfg.steps` Adam steps over
    `seed`'s batch order, clean (`method=None`) or through `AdversarialTrainer` with `method` at
    `budget=eps` relative. Returns the model in eval mode, the method's hook removed, and the
    mean over steps of the relative norm the method added (None for clean training)."""
    torch.manual_seed(seed)
    model = BagClassifier(cfg).to(cfg.device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    pert = trainer = None
    if method is not None:
        pert = mat.create_perturbation(method, model.emb, budget=eps, radius="relative", seed=seed)
        trainer = mat.AdversarialTrainer({"emb": pert})
    tokens, labels = data["train"]
    order = torch.Generator().manual_seed(seed)  # its own: no method can shift the batches
    perm, used, realised = torch.randperm(len(labels), generator=order), 0, []
    for _ in range(cfg.steps):
        if used + cfg.batch > len(perm):  # a new epoch (the last partial batch is dropped)
            perm, used = torch.randperm(len(labels), generator=order), 0
        idx = perm[used : used + cfg.batch].to(cfg.device)
        used += cfg.batch
        x, y = tokens[idx], labels[idx]

        def closure(x=x, y=y) -> tuple[torch.Tensor, torch.Tensor]:
            logits = model(x)  # SMART and R3F compare with the clean logits; others ignore them
            return F.cross_entropy(logits, y), logits

        if trainer is None:
            closure()[0].backward()
        else:
            realised.append(trainer.step(closure).delta_norm_relative["emb"])
        opt.step()
        opt.zero_grad(set_to_none=True)
    if pert is not None:
        pert.remove()
    return model.eval(), (float(np.mean(realised)) if realised else None)


def attack(cfg: RobustConfig, model: BagClassifier, split: tuple, radii: Sequence[float]):
    """(radii, samples) of 0/1: predicted right at the clean point and after every PGD iterate
    at that radius (radius 0: predicted right)."""
    tokens, labels = split
    result = mat.attack.robust_accuracy(
        lambda: model(tokens),
        labels,
        {"emb": model.emb},
        list(radii),
        norm="l2",
        radius="relative",
        steps=cfg.attack_steps,
    )
    return np.stack([r.numpy().astype(float) for r in result.robust])


def choose_eps(grid: Sequence[float], clean_val: np.ndarray, drop: float) -> float:
    """The budget rule: the smallest radius of `grid` whose accuracy under attack, in
    `clean_val` (seeds, 1 + len(grid): the clean accuracy first) averaged over seeds, is at least
    `drop` below the clean one; the largest radius if none is.

    >>> choose_eps([0.1, 0.2, 0.4], np.array([[0.9, 0.8, 0.6, 0.2]]), drop=0.25)
    0.2
    """
    mean = clean_val.mean(axis=0)
    for radius, accuracy in zip(grid, mean[1:]):
        if accuracy <= mean[0] - drop:
            return float(radius)
    return float(grid[-1])


def paired(arm: np.ndarray, reference: np.ndarray, resamples: int, seed: int) -> dict:
    """arm - reference on (seeds, samples) outcomes of the same samples: each seed's mean
    difference, their mean, and the two-level bootstrap's 95% interval (None with one seed,
    where resampling the samples alone would ignore the seed-to-seed variance).

    >>> out = paired(np.array([[1.0, 1.0], [1.0, 0.0]]), np.zeros((2, 2)), 1000, 0)
    >>> out["per_seed"], out["difference"]
    ([1.0, 0.5], 0.75)
    """
    if arm.shape != reference.shape:
        raise ValueError(f"paired: outcomes of shapes {arm.shape} and {reference.shape} differ")
    d = arm - reference
    out = {"per_seed": d.mean(axis=1).tolist(), "difference": float(d.mean(axis=1).mean())}
    if d.shape[0] < 2:
        return out | {"ci95": None, "above_zero": None}
    low, high = np.percentile(two_level_means(d, resamples, seed), [2.5, 97.5])
    return out | {"ci95": [float(low), float(high)], "above_zero": bool(low > 0)}


def run(cfg: RobustConfig = RobustConfig(), progress: bool = True) -> dict:
    """Train every arm on every seed and attack each on its seed's test set; JSON-ready: per
    arm the accuracy per seed and radius, and every paired difference."""
    if cfg.device.startswith("cuda") and not torch.cuda.is_available():
        raise RuntimeError(f"perf robust: device {cfg.device!r} asked for, but CUDA is unavailable")
    unknown = sorted(set(cfg.methods) - set(mat.list_perturbations()))
    if unknown:
        raise ValueError(
            f"perf robust: unknown method(s) {', '.join(unknown)}; "
            f"registered: {', '.join(mat.list_perturbations())}"
        )
    start = time.perf_counter()
    weights = token_weights(cfg)
    seeds = list(range(cfg.seeds))
    data = {s: splits(cfg, weights, s) for s in seeds}
    arms = ("clean", *cfg.methods)
    bar = progress_bar(
        total=len(arms) * len(seeds), desc="perf robust", unit="model", disable=not progress
    )
    # Clean training first: it needs no eps, and the budget rule reads its validation curve.
    models = {}
    for s in seeds:
        models["clean", s] = train(cfg, data[s], s, None, 0.0)
        bar.update()
    val = np.stack(
        [attack(cfg, models["clean", s][0], data[s]["val"], (0.0, *cfg.eps_grid)) for s in seeds]
    ).mean(axis=2)
    eps = cfg.eps if cfg.eps is not None else choose_eps(cfg.eps_grid, val, cfg.drop)
    radii = (0.0, eps / 2, eps, 2 * eps)
    outcomes: dict[str, np.ndarray] = {}  # arm -> (seeds, radii, test samples) of 0/1
    for arm in arms:
        for s in seeds:
            if arm != "clean":
                models[arm, s] = train(cfg, data[s], s, arm, eps)
                bar.update()
        outcomes[arm] = np.stack(
            [attack(cfg, models[arm, s][0], data[s]["test"], radii) for s in seeds]
        )
    bar.close()
    rows = [
        {
            "arm": arm,
            "mean": outcomes[arm].mean(axis=(0, 2)).tolist(),  # per radius
            "per_seed": outcomes[arm].mean(axis=2).tolist(),  # (seeds, radii)
            "realised_budget": [models[arm, s][1] for s in seeds],
        }
        for arm in arms
    ]
    comparisons = [
        {"arm": arm, "reference": ref, "radius": radius}
        | paired(outcomes[arm][:, i], outcomes[ref][:, i], cfg.resamples, cfg.bootstrap_seed)
        for ref in REFERENCES
        if ref in outcomes
        for arm in arms
        if arm not in (ref, "clean")  # clean vs random would mirror random vs clean
        for i, radius in enumerate(radii)
    ]
    return {
        "suite": "robust",
        "config": asdict(cfg),
        "eps": eps,
        "eps_rule": {
            "chosen": cfg.eps is None,
            "grid": list(cfg.eps_grid),
            "clean_val_accuracy": val.mean(axis=0).tolist(),  # radius 0, then the grid's
        },
        "radii": list(radii),
        "seeds": seeds,
        "device": cfg.device,
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "seconds": time.perf_counter() - start,
        "rows": rows,
        "comparisons": comparisons,
    }


def format_table(result: dict) -> str:
    cfg, eps, radii = result["config"], result["eps"], result["radii"]
    rule = result["eps_rule"]
    names = [_radius_name(r, eps) for r in radii]
    threads = f"{result['threads']} thread" + ("s" if result["threads"] != 1 else "")
    val = rule["clean_val_accuracy"]
    curve = ", ".join(f"{r:g}: {a:.3f}" for r, a in zip(rule["grid"], val[1:]))
    how = (
        [
            f"eps = {eps:g} of the clean embedding's norm, for every method; the budget rule: the "
            "smallest radius",
            f"  at which clean training's validation accuracy under attack is >= {cfg['drop']:g} "
            f"below its clean {val[0]:.3f}",
            f"  (attacked: {curve})",
        ]
        if rule["chosen"]
        else [f"eps = {eps:g} of the clean embedding's norm, for every method (fixed by eps=)"]
    )
    lines = [
        f"Robust accuracy (not a timing): a {cfg['seq_len']}-token bag classifier, d="
        f"{cfg['d_model']}, {cfg['steps']} Adam steps per arm,",
        f"  {len(result['seeds'])} paired seeds x {cfg['test']} test sequences, on "
        f"{result['device']} ({threads}, {result['seconds']:.0f} s)",
        *how,
        f"attack: L2 PGD on the embeddings, relative radius, {cfg['attack_steps']} steps of "
        "2.5 radius / steps, no random",
        "  start; robust = right at the clean point and at every iterate",
        "budget: the realised mean relative norm of what the method added in training",
        "",
        f"{'arm':<8} {'budget':>7} " + " ".join(f"{n:>7}" for n in names),
    ]
    for row in result["rows"]:
        budget = row["realised_budget"]
        shown = "-" if budget[0] is None else f"{np.mean(budget):.3f}"
        lines.append(f"{row['arm']:<8} {shown:>7} " + " ".join(f"{a:>7.3f}" for a in row["mean"]))
    lines += [
        "",
        "paired difference in accuracy, arm - reference, sequence by sequence within a seed: the "
        "mean over seeds",
        "  [95% two-level bootstrap: seeds, then test sequences within each, "
        f"{cfg['resamples']} resamples];",
        "  >0 or <0: the interval excludes 0",
        "",
        f"{'arm':<8} {'vs':<7} " + " ".join(f"{n:>24}" for n in names) + f" {'CI>0 at eps':>11}",
    ]
    at_eps = radii.index(eps)
    for ref in REFERENCES:
        cells: dict[str, list] = {}
        for c in result["comparisons"]:
            if c["reference"] == ref:
                cells.setdefault(c["arm"], []).append(c)
        for arm, row in cells.items():
            above = row[at_eps]["above_zero"]
            verdict = "-" if above is None else "yes" if above else "no"
            shown = " ".join(f"{_cell(c):>24}" for c in row)
            lines.append(f"{arm:<8} {ref:<7} {shown} {verdict:>11}")
        lines.append("")
    return "\n".join(lines).rstrip()


def _radius_name(radius: float, eps: float) -> str:
    return {0.0: "clean", eps / 2: "eps/2", eps: "eps", 2 * eps: "2 eps"}.get(radius, f"{radius:g}")


def _cell(c: dict) -> str:
    if c["ci95"] is None:  # one seed: no interval
        return _signed(c["difference"])
    low, high = c["ci95"]
    mark = ">0" if low > 0 else "<0" if high < 0 else "  "
    return f"{_signed(c['difference'])} [{_signed(low)},{_signed(high)}]{mark}"


def _signed(x: float) -> str:
    # A percentile between two equal resampled means can land a rounding error below 0.
    return f"{x:+.3f}".replace("-0.000", "+0.000")
