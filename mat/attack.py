"""Attack: L2 and Linf PGD in embedding space, the robustness adversarial training exists to buy.

The attack perturbs named sites of a model in eval mode: modules whose output (or the first
element of a tuple output) is a floating-point embedding, e.g. an `nn.Embedding` or an
`nn.Linear`. Each site gets its own float32 delta, added to its output by the attack's own
forward hook (there for the attack only), and its own ball: per sample or per position, of
radius eps ("absolute") or eps times the clean output's norm ("relative"). Only the deltas are
differentiated (`torch.autograd.grad`), so the model's parameters and their `.grad`, its
training flags, its hooks and the global RNG are exactly as they were afterwards.

`robust_accuracy` runs it at several radii. A position counts as robust at a radius only if its
prediction is right at the clean point and at every iterate of the attack: an iterate that flips
it is an adversarial example inside the ball, whatever the later steps do.

>>> import torch
>>> from torch import nn
>>> emb = nn.Embedding(4, 2).eval()  # the logits are the embeddings themselves here
>>> with torch.no_grad():
...     _ = emb.weight.copy_(torch.tensor([[1.0, 0.0], [0.0, 1.0], [0.2, 0.0], [0.0, 3.0]]))
>>> tokens, labels = torch.arange(4), torch.tensor([0, 1, 0, 1])
>>> result = robust_accuracy(lambda: emb(tokens), labels, {"emb": emb}, [0.0, 0.5, 1.0])
>>> result.accuracy  # margins 1, 1, 0.2, 3; an L2 ball of radius eps takes eps * sqrt(2) off
(1.0, 0.75, 0.25)
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from mat.config import RADII, check_choice, check_number
from mat.perturbation import split_output
from mat.update import group_dims, group_norm, normalised_step_, project_

NORMS = ("l2", "linf")
GROUPS = ("sample", "token")  # the ball's groups: all axes but the first, or the last axis
IGNORE_INDEX = -100  # a label that does not count, as in F.cross_entropy

Loss = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


@dataclass(frozen=True)
class AttackResult:
    """What one attack found at one radius. `robust` and `counted` have the labels' shape and
    live on the CPU; `robust` is False where a position does not count, so `robust[counted]`
    are the outcomes that matter."""

    eps: float  # the radius (a fraction of the clean norm r with radius="relative")
    deltas: dict[str, torch.Tensor]  # per site, the final delta: float32, on its output's device
    robust: torch.Tensor  # bool: predicted right at the clean point and after every iterate
    counted: torch.Tensor  # bool: label != -100
    clean_loss: float  # the mean of what the loss returns at the clean point
    loss: float  # the same at the final iterate: the loss under attack

    @property
    def accuracy(self) -> float:
        """Robust accuracy: the fraction of counted positions right at every point tried."""
        return float(self.robust[self.counted].float().mean())


@dataclass(frozen=True)
class RobustAccuracy:
    """Accuracy under attack at each radius, and the per-position outcomes behind it (radius 0
    is the clean point: `robust` is "predicted right" and `loss` the clean loss there)."""

    radii: tuple[float, ...]  # as given; 0 is the clean point
    accuracy: tuple[float, ...]  # per radius: the fraction of counted positions robust there
    robust: tuple[torch.Tensor, ...]  # per radius: bool, the labels' shape, on the CPU
    loss: tuple[float, ...]  # per radius: the mean loss under attack
    counted: torch.Tensor  # bool, the labels' shape: label != -100


def cross_entropy(logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """The default objective: the cross-entropy of each counted position, in float32 (the attack
    maximises its sum, so each sample's delta gets its own sample's gradient, unscaled by B).

    Args:
        logits: scores (..., C), in any floating dtype.
        labels: class indices of the logits' leading shape; -100 does not count.

    >>> cross_entropy(torch.zeros(3, 2), torch.tensor([0, -100, 1])).tolist()  # log 2 twice
    [0.6931471824645996, 0.6931471824645996]
    """
    counted = labels != IGNORE_INDEX
    return F.cross_entropy(logits[counted].float(), labels[counted], reduction="none")


def pgd(
    forward: Callable[[], torch.Tensor],
    labels: torch.Tensor,
    sites: Mapping[str, nn.Module],
    *,
    eps: float,
    steps: int = 10,
    step_size: float | None = None,
    norm: str = "l2",
    random_start: bool = False,
    radius: str = "absolute",
    granularity: str = "sample",
    masks: Mapping[str, torch.Tensor] | None = None,
    seed: int = 0,
    loss: Loss | None = None,
    model: nn.Module | None = None,
) -> AttackResult:
    """Projected gradient ascent on the loss, over a delta added to each site's output.

    `forward()` runs the model on a fixed batch and returns its logits (..., C); `labels` has
    the logits' leading shape, class indices with -100 where a position does not count. Every
    site module must be in eval mode: the attack measures the model as deployed, and training
    mode would make it stochastic (dropout) and switch the library's own training hooks on.
    The attack sees only the sites; pass `model=` to have every module of the model checked
    too (a dropout above the sites left in training mode makes every number a random draw).

    From delta_0 (zero, or with `random_start` uniform in the ball, drawn on the CPU from a
    generator seeded by `seed`), `steps` iterates delta_t = Proj(delta_{t-1} + step_size * u),
    u the gradient of the objective normalised per group ("l2": g / ||g||, projected onto the
    L2 ball of the group) or its sign ("linf": then clamped to [-eps, eps] per entry). Groups
    are samples (all axes but the first) or positions (the last axis, `granularity="token"`).
    `step_size` defaults to 2.5 * eps / steps (Madry et al.): the steps add up to more than
    the ball's diameter, so the iterates reach its surface and still move along it. With
    `radius="relative"` (L2 only: a norm r scales an L2 ball, not a per-entry box), eps and
    step_size are fractions of r, the norm of the site's clean output per group. `masks` maps
    site names to masks of the output's leading axes, e.g. (B, L) for a (B, L, D) output, 1 or
    True where a position is real: padded positions get no delta and do not count in r.

    The objective is `loss(logits, labels).sum()`, by default the cross-entropy summed over the
    counted positions. It costs steps + 2 forwards (a clean one, one per step with a gradient
    for the deltas only, a final one) and returns an `AttackResult`: the final deltas, which
    positions stayed right at the clean point and after every iterate, and the means of what
    `loss` returns at the clean point and at the final iterate.

    Args:
        forward: runs the model on a fixed batch and returns its logits (..., C).
        labels: class indices of the logits' leading shape, -100 where a position does not count.
        sites: the modules whose outputs get a delta, by name; each in eval mode.
        eps: each group's radius (a fraction of r with `radius="relative"`).
        steps: gradient steps, one forward and one backward each.
        step_size: the length of each step; None is 2.5 * eps / steps.
        norm: "l2" (normalised steps, an L2 ball) or "linf" (signed steps, clamped per entry).
        random_start: start uniform in the ball, not at zero.
        radius: "absolute", or "relative": eps and step_size are fractions of r (L2 only).
        granularity: the groups: "sample" (all axes but the first) or "token" (the last axis).
        masks: per site, a mask of its output's leading axes: 1 or True where a position is real.
        seed: seeds the generator of the random start.
        loss: the per-position objective `loss(logits, labels)`, summed; None is `cross_entropy`.
        model: the whole model, to check that every module of it is in eval mode.

    >>> emb = nn.Embedding(2, 2).eval()
    >>> with torch.no_grad():
    ...     _ = emb.weight.copy_(torch.eye(2))  # logits = embeddings: margins of 1
    >>> result = pgd(lambda: emb(torch.arange(2)), torch.arange(2), {"emb": emb}, eps=0.75,
    ...              norm="linf")
    >>> result.deltas["emb"].tolist(), result.robust.tolist()  # each margin 1 - 2 * 0.75 < 0
    ([[-0.75, 0.75], [0.75, -0.75]], [False, False])
    """
    _check_options(eps, steps, step_size, norm, radius, granularity)
    if torch.is_inference_mode_enabled():
        raise RuntimeError(
            "pgd needs autograd for the deltas: call it outside torch.inference_mode() "
            "(inside torch.no_grad() is fine)"
        )
    step_size = 2.5 * eps / steps if step_size is None else step_size
    loss = cross_entropy if loss is None else loss
    _check_eval(model)
    attacked = _make_sites(sites, masks, granularity, radius == "relative")
    generator = torch.Generator().manual_seed(seed)  # its own: the global RNG is never drawn
    handles = []
    try:
        for site in attacked:
            handles.append(site.module.register_forward_hook(site.hook))
        with torch.no_grad():  # the clean pass: the hooks add nothing, only record the outputs
            logits = _run(forward, labels, attacked)
            labels = labels.to(logits.device)
            robust, clean_loss = _correct(logits, labels), _mean(loss(logits, labels))
        leaves = [site.start(eps, norm, random_start, generator) for site in attacked]
        for _ in range(steps):
            with torch.enable_grad():  # also under a caller's torch.no_grad()
                logits = _run(forward, labels, attacked)
                objective = loss(logits, labels).sum()
                if not objective.requires_grad:
                    raise RuntimeError(
                        "pgd: the loss does not depend on the sites' deltas through autograd; "
                        "does forward() run the model under torch.no_grad(), or detach a site?"
                    )
                grads = torch.autograd.grad(objective, leaves, allow_unused=True)
            robust &= _correct(logits, labels)
            for site, grad in zip(attacked, grads):
                site.step(grad, eps, step_size, norm)
        with torch.no_grad():
            logits = _run(forward, labels, attacked)
            robust &= _correct(logits, labels)
            final_loss = _mean(loss(logits, labels))
    finally:
        for handle in handles:
            handle.remove()
    counted = (labels != IGNORE_INDEX).cpu()
    return AttackResult(
        eps=float(eps),
        deltas={site.name: leaf.detach() for site, leaf in zip(attacked, leaves)},
        robust=robust.cpu() & counted,
        counted=counted,
        clean_loss=clean_loss,
        loss=final_loss,
    )


def robust_accuracy(
    forward: Callable[[], torch.Tensor],
    labels: torch.Tensor,
    sites: Mapping[str, nn.Module],
    radii: Sequence[float],
    **options: Any,
) -> RobustAccuracy:
    """Accuracy under `pgd` at each radius (0: the clean accuracy), each radius attacked afresh
    with the same `options` (pgd's keywords, all but eps).

    Args:
        forward: runs the model on a fixed batch and returns its logits, as `pgd`'s.
        labels: class indices of the logits' leading shape, -100 where a position does not count.
        sites: the modules whose outputs get a delta, by name, as `pgd`'s.
        radii: the radii to attack at, each afresh; 0 is the clean point.
        **options: `pgd`'s keywords, all but eps, the same at every radius.

    >>> emb = nn.Embedding(2, 2).eval()
    >>> with torch.no_grad():
    ...     _ = emb.weight.copy_(torch.eye(2))  # margins of 1: robust while eps * sqrt(2) < 1
    >>> forward = lambda: emb(torch.arange(2))
    >>> robust_accuracy(forward, torch.arange(2), {"emb": emb}, [0.0, 0.7, 0.8]).accuracy
    (1.0, 1.0, 0.0)
    """
    if "eps" in options:
        raise TypeError("robust_accuracy: pass the radii, not eps= (one attack per radius)")
    if isinstance(radii, (int, float)) or not len(radii):
        raise ValueError(f"robust_accuracy: radii must be a non-empty list, got {radii!r}")
    for r in radii:
        check_number("robust_accuracy", "each radius", r, strict=False)
    if options.get("step_size") is not None:  # before radius 0's forward, not at the first attack
        check_number("mat.attack", "step_size", options["step_size"])
    _check_eval(options.get("model"))
    results = []
    for r in radii:
        if r == 0:  # the clean point: no hook, nothing to attack
            results.append(_clean(forward, labels, options.get("loss") or cross_entropy))
        else:
            results.append(pgd(forward, labels, sites, eps=r, **options))
    return RobustAccuracy(
        radii=tuple(float(r) for r in radii),
        accuracy=tuple(result.accuracy for result in results),
        robust=tuple(result.robust for result in results),
        loss=tuple(result.loss for result in results),
        counted=results[0].counted,
    )


class _Site:
    """One attacked module: the hook that adds its delta, its mask and its ball."""

    def __init__(self, name: str, module: nn.Module, mask: Any, granularity: str, relative: bool):
        self.name, self.module, self.mask = name, module, mask
        self.granularity, self.relative = granularity, relative
        self.delta: torch.Tensor | None = None  # float32 leaf; None during the clean pass
        self.weight: torch.Tensor | None = None  # the mask, broadcastable to the output
        self.scale: torch.Tensor | None = None  # r per group (relative radius)
        self.shape: torch.Size | None = None
        self.device: torch.device | None = None
        self.calls = 0  # forwards of this module in the current pass

    def hook(self, module: nn.Module, args: Any, output: Any) -> Any:
        self.calls += 1
        if self.calls > 1:
            raise ValueError(
                f"site '{self.name}': {type(module).__name__} ran twice in one forward(); the "
                f"attack adds one delta per site per forward: name a module that runs once"
            )
        y, rebuild = split_output(output, self.name, module, "the attack")
        if self.delta is None:
            self._record(y)
            return None  # the clean pass: the output is the bare module's
        assert self.shape is not None  # recorded by the clean pass, which runs first
        if y.shape != self.shape:
            raise ValueError(
                f"site '{self.name}': output shape {tuple(y.shape)} differs from the clean "
                f"pass's {tuple(self.shape)}; forward() must run the same batch every time"
            )
        added = self.delta if self.weight is None else self.delta * self.weight
        return rebuild(y + added.to(y.dtype))

    def _record(self, y: torch.Tensor) -> None:
        if y.ndim < 2:
            raise ValueError(
                f"site '{self.name}': output of shape {tuple(y.shape)}; an embedding has a "
                f"batch axis and a feature axis, e.g. (B, D) or (B, L, D)"
            )
        self.shape, self.device = y.shape, y.device
        if self.mask is not None:
            lead = tuple(y.shape[: self.mask.ndim])
            if self.mask.ndim >= y.ndim or tuple(self.mask.shape) != lead:
                raise ValueError(
                    f"site '{self.name}': mask of shape {tuple(self.mask.shape)} does not fit "
                    f"output of shape {tuple(y.shape)}; it must equal the output's leading "
                    f"axes, e.g. {tuple(y.shape[:-1])}"
                )
            mask = self.mask.to(device=y.device, dtype=torch.float32)
            self.weight = mask.reshape(*mask.shape, *([1] * (y.ndim - mask.ndim)))
        if self.relative:
            x = y.detach().float() if self.weight is None else y.detach().float() * self.weight
            tiny = torch.finfo(torch.float32).tiny  # an all-padding group gets no room to move
            self.scale = group_norm(x, self._dims()).clamp_min(tiny)

    def _dims(self) -> tuple[int, ...]:
        assert self.shape is not None  # recorded by the clean pass, which runs first
        return group_dims(self.granularity, len(self.shape))

    def _radius(self, eps: float) -> float | torch.Tensor:
        return eps if self.scale is None else eps * self.scale

    def start(
        self, eps: float, norm: str, random_start: bool, generator: torch.Generator
    ) -> torch.Tensor:
        """delta_0: zeros, or uniform in the ball (drawn on the CPU: same seed, same draws);
        returns it, the leaf the attack's gradients are taken for."""
        assert self.shape is not None  # recorded by the clean pass, which runs first
        if not random_start:
            delta = torch.zeros(self.shape, device=self.device)
        elif norm == "linf":
            delta = (torch.rand(self.shape, generator=generator) * 2 - 1).to(self.device) * eps
        else:
            delta = self._uniform_l2(eps, generator)
        if self.weight is not None:
            delta = delta * self.weight
        self.delta = delta.requires_grad_(True)
        return self.delta

    def _uniform_l2(self, eps: float, generator: torch.Generator) -> torch.Tensor:
        """Uniform in each group's L2 ball: a Gaussian direction, a length eps * u^(1/n), n the
        group's real entries (the volume of a ball grows as radius^n)."""
        assert self.shape is not None  # recorded by the clean pass, which runs first
        dims = self._dims()
        direction = torch.randn(self.shape, generator=generator).to(self.device)
        real = torch.ones(self.shape, device=self.device)
        if self.weight is not None:
            direction, real = direction * self.weight, real * self.weight
        n = real.sum(dim=dims, keepdim=True).clamp_min(1.0)
        u = torch.rand(n.shape, generator=generator).to(self.device)
        tiny = torch.finfo(torch.float32).tiny
        direction = direction / group_norm(direction, dims).clamp_min(tiny)
        return direction * u.pow(1.0 / n) * self._radius(eps)

    @torch.no_grad()
    def step(self, grad: torch.Tensor | None, eps: float, step_size: float, norm: str) -> None:
        """One ascent step on delta, in place, then back into the ball."""
        if grad is None:  # the loss does not reach this site: it keeps its delta
            return
        grad = grad.float()
        if not bool(torch.isfinite(grad).all()):
            raise FloatingPointError(
                f"site '{self.name}': the loss's gradient is not finite; check the logits"
            )
        delta = self.delta
        assert delta is not None  # made by start(), before any step
        dims = self._dims()
        if norm == "linf":
            normalised_step_(delta, grad, step_size, "sign", dims)
            delta.clamp_(-eps, eps)
        else:
            # A confidently right sample's gradient can be 1e-27 (a saturated softmax): divided
            # by its largest entry first, its squares do not underflow and no guard shortens its
            # step, so it moves a full step like any other (a zero gradient stays zero).
            tiny = torch.finfo(torch.float32).tiny
            grad = grad / grad.abs().amax(dim=dims, keepdim=True).clamp_min(tiny)
            normalised_step_(delta, grad, self._radius(step_size), "l2", dims)
            project_(delta, self._radius(eps), dims)


def _check_options(
    eps: Any, steps: Any, step_size: Any, norm: Any, radius: Any, granularity: Any
) -> None:
    check_number("mat.attack", "eps", eps)
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise ValueError(f"mat.attack config: steps must be an int >= 1, got {steps!r}")
    if step_size is not None:
        check_number("mat.attack", "step_size", step_size)
    check_choice("mat.attack", "norm", norm, NORMS)
    check_choice("mat.attack", "radius", radius, RADII)
    check_choice("mat.attack", "granularity", granularity, GROUPS)
    if radius == "relative" and norm != "l2":
        raise ValueError(
            "mat.attack config: radius 'relative' needs norm 'l2' (a norm r scales an L2 "
            "ball; an Linf box has no such r)"
        )


def _check_eval(model: nn.Module | None) -> None:
    if model is None:
        return
    if not isinstance(model, nn.Module):
        raise TypeError(f"mat.attack: model must be an nn.Module, got {type(model).__name__}")
    training = [name or type(model).__name__ for name, m in model.named_modules() if m.training]
    if training:
        raise ValueError(
            f"mat.attack: {type(model).__name__} has modules in training mode "
            f"({', '.join(training[:3])}{', ...' if len(training) > 3 else ''}); call "
            f"model.eval() first: dropout would make the attack's numbers random draws"
        )


def _make_sites(sites: Any, masks: Any, granularity: str, relative: bool) -> list[_Site]:
    if not isinstance(sites, Mapping) or not sites:
        raise TypeError(
            f"pgd: sites must be a non-empty mapping of names to modules, e.g. "
            f"{{'tokens': model.embed}}, got {sites!r}"
        )
    masks = dict(masks or {})
    unknown = sorted(set(masks) - set(sites))
    if unknown:
        raise ValueError(
            f"pgd: masks for unknown site(s) {', '.join(unknown)}; sites: {', '.join(sites)}"
        )
    seen: dict[int, str] = {}
    for name, module in sites.items():
        if not isinstance(module, nn.Module):
            raise TypeError(
                f"site '{name}': expected an nn.Module (e.g. nn.Embedding, nn.Linear), "
                f"got {type(module).__name__}"
            )
        if id(module) in seen:
            raise ValueError(f"sites '{seen[id(module)]}' and '{name}' are the same module")
        seen[id(module)] = name
        training = [sub for sub, m in module.named_modules() if m.training]
        if training:
            what = "is" if module.training else f"has submodules ({', '.join(training[:3])})"
            raise ValueError(
                f"site '{name}': {type(module).__name__} {what} in training mode; call "
                f"model.eval() first: the attack measures the model as deployed, and training "
                f"mode makes it stochastic (dropout) and switches training hooks on"
            )
        if name in masks and not isinstance(masks[name], torch.Tensor):
            raise TypeError(f"site '{name}': mask must be a tensor, got {type(masks[name])}")
    return [_Site(name, m, masks.get(name), granularity, relative) for name, m in sites.items()]


def _run(
    forward: Callable[[], torch.Tensor], labels: torch.Tensor, sites: list[_Site]
) -> torch.Tensor:
    """One forward, its logits checked against the labels and every site seen once."""
    for site in sites:
        site.calls = 0
    logits = forward()
    if not (isinstance(logits, torch.Tensor) and logits.is_floating_point() and logits.ndim):
        raise TypeError(
            f"pgd: forward() must return the logits, a float tensor (..., C), got "
            f"{type(logits).__name__}; wrap the model, e.g. lambda: model(x).logits"
        )
    kind = labels.dtype if isinstance(labels, torch.Tensor) else type(labels).__name__
    if kind not in (torch.int64, torch.int32, torch.int16, torch.int8, torch.uint8):
        raise TypeError(f"pgd: labels must be an integer tensor of class indices, got {kind}")
    if tuple(labels.shape) != tuple(logits.shape[:-1]):
        raise ValueError(
            f"pgd: labels of shape {tuple(labels.shape)} do not fit logits of shape "
            f"{tuple(logits.shape)}; labels need the logits' leading shape "
            f"{tuple(logits.shape[:-1])} (-100 where a position does not count)"
        )
    if labels.numel() == 0:
        raise ValueError(
            f"pgd: the batch is empty (labels of shape {tuple(labels.shape)}, logits of shape "
            f"{tuple(logits.shape)}); forward() must run at least one example"
        )
    if not bool((labels != IGNORE_INDEX).any()):
        raise ValueError("pgd: no position counts (every label is -100)")
    for site in sites:
        if site.calls == 0:
            raise ValueError(
                f"site '{site.name}': {type(site.module).__name__} never ran in forward(); "
                f"name a module the model calls"
            )
    return logits


def _correct(logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    return logits.detach().argmax(dim=-1) == labels.to(logits.device)


def _mean(values: torch.Tensor) -> float:
    return float(values.detach().float().mean())


def _clean(forward: Callable[[], torch.Tensor], labels: torch.Tensor, loss: Loss) -> AttackResult:
    """Radius 0: the clean prediction and loss, no hooks."""
    with torch.no_grad():
        logits = _run(forward, labels, [])
        labels = labels.to(logits.device)
        clean_loss = _mean(loss(logits, labels))
        counted = (labels != IGNORE_INDEX).cpu()
        robust = _correct(logits, labels).cpu() & counted
    return AttackResult(0.0, {}, robust, counted, clean_loss, clean_loss)
