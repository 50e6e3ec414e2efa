"""MomentPerturbation: a MAT site on the output of any module, through a forward hook."""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from typing import Any

import torch
import torch.distributed as dist
from torch import nn

from mat.config import PerturbationConfig
from mat.update import group_dims, group_norm, mean_group_norm, moment_update_, project_


class MomentPerturbation:
    """Adds a moment-based adversarial perturbation delta to a module's output.

    The module is any `nn.Module` whose output (or the first element of a tuple output) is a
    floating-point embedding: an `nn.Embedding`, a linear projection, a feature join, a Hugging
    Face model's `get_input_embeddings()`. A forward hook adds delta while the perturbation is
    armed *and* the module is in training mode; otherwise the hook returns None and the output is
    bit-identical to the bare module's. The module itself is untouched: same identity, same
    parameters and `state_dict` keys, tied weights intact. delta, its moments m and v, and the
    update count t live here, in float32, outside the model's parameters, buffers and optimizer.

    The update (`update()`, after a backward) is the paper's, exactly (see `mat.update`):
    Adam-style moments with bias correction by the number of updates, then a step of length
    `step_size` (alpha) along D_t / ||D_t||_F and a projection onto the ball of radius `eps`.
    Because the step is normalised, `lr` (the paper's eta) cancels; it is kept so the maths
    reads like the paper. The hyper-parameters are `PerturbationConfig`'s (defaults: eps 1.0,
    step_size 1.0, lr 1.0, betas (0.9, 0.999), eps_div 1e-8, granularity "sample", init_std
    0, radius "absolute", direction "moment"): pass them as keywords or as one `config=`, not
    both. `direction="random"` is a control: the same norms, random directions. With
    `radius="relative"`, eps and step_size are fractions of the norm of the module's clean
    output per group (a sample's, a position's), so the model cannot escape the perturbation by
    scaling its embeddings up.

    Usually an `AdversarialTrainer` drives it. By hand, one ascent step on a fresh batch is:

    >>> emb = nn.Embedding(10, 4)
    >>> pert = MomentPerturbation(emb, eps=0.5)
    >>> tokens = torch.tensor([[1, 2, 3]])
    >>> with pert.armed():
    ...     emb(tokens).pow(2).sum().backward()
    >>> pert.update()
    True
    >>> round(pert.delta.norm().item(), 4)  # one unit-length step, projected onto eps = 0.5
    0.5
    >>> pert.remove()
    """

    def __init__(
        self,
        module: nn.Module,
        *,
        eps: float | None = None,
        step_size: float | None = None,
        lr: float | None = None,
        betas: tuple[float, float] | None = None,
        eps_div: float | None = None,
        granularity: str | None = None,
        init_std: float | None = None,
        radius: str | None = None,
        direction: str | None = None,
        seed: int = 0,
        name: str | None = None,
        config: PerturbationConfig | None = None,
    ) -> None:
        if not isinstance(module, nn.Module):
            raise TypeError(
                f"MomentPerturbation wraps an nn.Module (e.g. nn.Embedding, nn.Linear), "
                f"got {type(module).__name__}"
            )
        # The hyper-parameters come from `config` or from the keywords (unset ones take
        # PerturbationConfig's defaults), never from both: a keyword beside a config would be
        # silently ignored.
        given = dict(
            eps=eps,
            step_size=step_size,
            lr=lr,
            betas=betas,
            eps_div=eps_div,
            granularity=granularity,
            init_std=init_std,
            radius=radius,
            direction=direction,
        )
        given = {k: v for k, v in given.items() if v is not None}
        if config is not None and given:
            raise TypeError(
                f"MomentPerturbation: pass config= or the keyword arguments, not both "
                f"(got config and {', '.join(given)})"
            )
        self.config = config or PerturbationConfig(**given)
        self.module = module
        self.name = name or type(module).__name__
        # Its own generator: switching MAT on never shifts the global RNG stream.
        self.generator = torch.Generator().manual_seed(seed)
        self.delta: torch.Tensor | None = None
        self.m: torch.Tensor | None = None
        self.v: torch.Tensor | None = None
        self.t = 0  # number of updates of the current delta, for the bias correction
        self.skipped = 0  # updates skipped because the gradient was not finite (all time)
        self._armed = False
        self._clean = False  # armed, but adds zeros: the clean pass that still yields a gradient
        self._leaf: torch.Tensor | None = None  # what the hook added; its .grad drives update()
        self._scale: torch.Tensor | None = None  # r per group of the last pass (relative radius)
        self._mask: torch.Tensor | None = None
        self._handle = module.register_forward_hook(self._hook)

    # -- arming -----------------------------------------------------------------------------

    def arm(self, clean: bool = False) -> None:
        """Start adding delta (zeros if `clean`) to the module's training-mode outputs."""
        self._armed, self._clean, self._leaf = True, clean, None

    def disarm(self) -> None:
        """Stop perturbing: the hook returns None again."""
        self._armed, self._clean = False, False

    @contextlib.contextmanager
    def armed(self, clean: bool = False) -> Iterator[MomentPerturbation]:
        """Armed inside the block, disarmed after it (also on an exception)."""
        self.arm(clean)
        try:
            yield self
        finally:
            self.disarm()

    def set_mask(self, mask: torch.Tensor | None) -> None:
        """Padding mask for the next forwards: 1/True where a position is real, 0 where padded.

        Its shape is the output's leading axes, e.g. (B, L) for a (B, L, D) output. Padded
        positions get no perturbation and so no gradient, and do not count in the norms.
        """
        if mask is not None and not isinstance(mask, torch.Tensor):
            raise TypeError(f"MAT site '{self.name}': mask must be a tensor, got {type(mask)}")
        self._mask = mask

    # -- state --------------------------------------------------------------------------------

    def reset(self) -> None:
        """Forget delta, its moments and t (a new batch, for per-sample granularities)."""
        self.delta = self.m = self.v = None
        self.t = 0
        self._leaf = None

    def update(self, grad_scale: float = 1.0, sync: bool = False) -> bool:
        """Take one MAT step from the gradient gathered since arming or the last update.

        `grad_scale` divides the gradient first (an AMP loss scale, a loss weight), so the moments
        see the gradient of the unscaled objective. With `sync`, a universal delta's gradient is
        averaged over the processes of the default group, so every rank keeps the same delta.
        Returns False, changing nothing, when no gradient reached the site, or when the gradient
        is not finite (counted in `skipped`).
        """
        leaf, self._leaf = self._leaf, None
        if leaf is None or leaf.grad is None:
            return False
        grad = leaf.grad.detach().float()
        if grad_scale != 1.0:
            grad = grad / grad_scale
        scale = self._scale
        if sync and self.config.persistent and dist.is_available() and dist.is_initialized():
            dist.all_reduce(grad)
            grad /= dist.get_world_size()
            if scale is not None:  # every rank's shared delta moves within the same ball
                scale = scale.clone()
                dist.all_reduce(scale)
                scale /= dist.get_world_size()
        if not bool(torch.isfinite(grad).all()):
            self.skipped += 1
            return False
        self.t += 1
        moment_update_(self.delta, self.m, self.v, grad, self.t, self.config, scale)
        if self.config.direction == "random":
            self._randomise_direction()
        return True

    def _randomise_direction(self) -> None:
        """The control: delta's norm per group kept, its direction drawn at random (on the CPU
        from this site's generator, so the same seed gives the same draws on any device)."""
        dims = group_dims(self.config.granularity, self.delta.ndim)
        noise = torch.randn(self.delta.shape, generator=self.generator).to(self.delta.device)
        if self._mask is not None and not self.config.persistent:
            noise = noise * self._mask_for(self.delta)  # padding stays unperturbed
        tiny = torch.finfo(noise.dtype).tiny
        length = group_norm(self.delta, dims)
        self.delta.copy_(noise.div_(group_norm(noise, dims).clamp_min(tiny)).mul_(length))

    def norm(self) -> float:
        """Mean norm of delta's groups (per sample, position, or whole); 0 before any forward."""
        return 0.0 if self.delta is None else mean_group_norm(self.delta, self.config.granularity)

    @property
    def pass_delta(self) -> torch.Tensor | None:
        """What the hook added in the current pass (zeros in a clean pass); None before it ran."""
        return None if self._leaf is None else self._leaf.detach()

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue the exact same trajectory."""

        def cpu(x: torch.Tensor | None) -> torch.Tensor | None:
            return None if x is None else x.detach().cpu().clone()

        return {
            "config": self.config.to_dict(),
            "delta": cpu(self.delta),
            "m": cpu(self.m),
            "v": cpu(self.v),
            "t": self.t,
            "skipped": self.skipped,
            "generator": self.generator.get_state(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what `state_dict()` returned; the config must match this site's."""
        saved = dict(state.get("config", {}))
        saved.setdefault("radius", "absolute")  # saved before there was a choice
        saved.setdefault("direction", "moment")
        if "betas" in saved:
            saved["betas"] = tuple(saved["betas"])
        mine = self.config.to_dict()
        if saved != mine:
            diff = sorted(k for k in set(saved) | set(mine) if saved.get(k) != mine.get(k))
            raise ValueError(
                f"MAT site '{self.name}': saved state was made with a different config "
                f"(differs in: {', '.join(diff)}); saved {saved}, this site {mine}"
            )
        self.delta, self.m, self.v = state["delta"], state["m"], state["v"]
        self.t, self.skipped = int(state["t"]), int(state["skipped"])
        self.generator.set_state(state["generator"])
        self._leaf = None

    def remove(self) -> None:
        """Detach the hook: the module is exactly as it was before wrapping."""
        self._handle.remove()
        self.disarm()

    def __repr__(self) -> str:
        return f"MomentPerturbation(name={self.name!r}, {self.config})"

    # -- the hook -------------------------------------------------------------------------------

    def _hook(self, module: nn.Module, args: Any, output: Any) -> Any:
        if not (self._armed and module.training):
            return None  # an exact no-op
        y, rebuild = self._split(output)
        if self.config.radius == "relative":
            self._scale = self._scale_of(y)
        leaf = self._leaf_for(y)
        added = leaf if self._mask is None else leaf * self._mask_for(y)
        return rebuild(y + added.to(y.dtype))

    def _split(self, output: Any) -> tuple[torch.Tensor, Callable[[torch.Tensor], Any]]:
        """The embedding inside the output, and how to put a changed one back."""
        if isinstance(output, torch.Tensor):
            y, rebuild = output, lambda new: new
        elif isinstance(output, (tuple, list)) and output and isinstance(output[0], torch.Tensor):
            y = output[0]
            if hasattr(output, "_fields"):  # a namedtuple takes its fields positionally

                def rebuild(new: torch.Tensor) -> Any:
                    return type(output)(new, *output[1:])
            else:

                def rebuild(new: torch.Tensor) -> Any:
                    return type(output)([new, *output[1:]])
        else:
            raise TypeError(
                f"MAT site '{self.name}': {type(self.module).__name__} returned "
                f"{type(output).__name__}; MAT needs a floating-point tensor, or a tuple whose "
                f"first element is one (the output of nn.Embedding, nn.Linear, ...)"
            )
        if not y.is_floating_point():
            raise TypeError(
                f"MAT site '{self.name}': {type(self.module).__name__} returned a {y.dtype} "
                f"tensor; MAT perturbs floating-point embeddings (float32, float16, bfloat16, ...)"
            )
        return y, rebuild

    def _shape_for(self, y: torch.Tensor) -> torch.Size:
        return y.shape[-1:] if self.config.persistent else y.shape

    def _leaf_for(self, y: torch.Tensor) -> torch.Tensor:
        """The tensor added to y in this pass; later forwards before `update()` reuse it."""
        shape = self._shape_for(y)
        if self._leaf is not None:
            if self._leaf.shape != shape:
                raise ValueError(
                    f"MAT site '{self.name}': the module ran again with output shape "
                    f"{tuple(y.shape)}, which does not fit the delta {tuple(self._leaf.shape)} "
                    f"of this pass; one site perturbs one output shape per pass"
                )
            return self._leaf
        if self.delta is None:
            self._init_state(y)
        elif self.delta.shape != shape:
            raise ValueError(
                f"MAT site '{self.name}': output shape {tuple(y.shape)} does not fit the current "
                f"delta {tuple(self.delta.shape)}; call reset() when a new batch starts "
                f"(AdversarialTrainer.step does) or use granularity='universal'"
            )
        elif self.delta.device != y.device:  # e.g. state loaded on CPU, model on a GPU
            self.delta, self.m, self.v = (x.to(y.device) for x in (self.delta, self.m, self.v))
        base = torch.zeros_like(self.delta) if self._clean else self.delta.detach().clone()
        self._leaf = base.requires_grad_(True)
        return self._leaf

    def _init_state(self, y: torch.Tensor) -> None:
        shape = self._shape_for(y)
        if self.config.init_std > 0:
            # Drawn on the CPU from this site's generator, so the same seed gives the same
            # start on every device and the global RNG stream is not touched.
            delta = torch.randn(shape, generator=self.generator) * self.config.init_std
            delta = delta.to(y.device)
            if self._mask is not None and not self.config.persistent:
                delta = delta * self._mask_for(y).float()
            eps = self.config.eps if self._scale is None else self._scale * self.config.eps
            project_(delta, eps, group_dims(self.config.granularity, delta.ndim))
        else:
            delta = torch.zeros(shape, dtype=torch.float32, device=y.device)
        self.delta = delta
        self.m = torch.zeros_like(delta)
        self.v = torch.zeros_like(delta)
        self.t = 0

    def _scale_of(self, y: torch.Tensor) -> torch.Tensor:
        """r: the clean output's norm per group, padding left out, detached (relative radius)."""
        x = y.detach().float()
        if self._mask is not None:
            x = x * self._mask_for(y)
        tiny = torch.finfo(torch.float32).tiny  # an all-zero group gets no room to move
        if not self.config.persistent:
            return group_norm(x, group_dims(self.config.granularity, x.ndim)).clamp_min(tiny)
        norms = torch.linalg.vector_norm(x, dim=-1)  # one per position
        real = norms.numel() if self._mask is None else self._mask.float().sum()
        return (norms.sum() / real).clamp_min(tiny)

    def _mask_for(self, y: torch.Tensor) -> torch.Tensor:
        """The mask with trailing singleton axes, checked against the output's leading axes."""
        mask = self._mask
        lead = tuple(y.shape[: mask.ndim])
        if mask.ndim >= y.ndim or tuple(mask.shape) != lead:
            raise ValueError(
                f"MAT site '{self.name}': padding mask of shape {tuple(mask.shape)} does not fit "
                f"output of shape {tuple(y.shape)}; it must equal the output's leading axes, "
                f"e.g. {tuple(y.shape[:-1])}"
            )
        mask = mask.to(device=y.device, dtype=torch.float32)
        return mask.reshape(*mask.shape, *([1] * (y.ndim - mask.ndim)))
