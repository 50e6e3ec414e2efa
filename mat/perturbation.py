"""Perturbation: the forward hook every method in `mat` shares (MAT, FreeLB, SMART, ...).

A method is a subclass that says what its delta starts as (`_init_delta`), how one gradient
moves it (`_step`), which schedule `AdversarialTrainer` runs for it (`schedule`, a
`mat.Schedule`), and what `budget=` means for its parameters (`budget_options`); the hook,
arming, padding masks, packed rows, granularities, the relative radius, state and checkpoints
live here.
"""

from __future__ import annotations

import abc
import contextlib
import dataclasses
import math
from collections.abc import Callable, Iterator
from typing import Any, ClassVar

import torch
import torch.distributed as dist
from torch import nn

from mat import packing
from mat.config import check_number
from mat.packing import Layout
from mat.schedule import ASCENT, Schedule
from mat.update import group_dims, group_norm


class Perturbation(abc.ABC):
    """Adds a perturbation delta to a module's output, through a forward hook.

    The module is any `nn.Module` whose output (or the first element of a tuple output) is a
    floating-point embedding: an `nn.Embedding`, a linear projection, a feature join, a Hugging
    Face model's `get_input_embeddings()`. The hook adds delta while the perturbation is armed
    *and* the module is in training mode; otherwise it returns None and the output is
    bit-identical to the bare module's. The module itself is untouched: same identity, same
    parameters and `state_dict` keys, tied weights intact. delta, any per-method state and the
    update count t live here, in float32, outside the model's parameters, buffers and optimizer.

    Subclasses set `method` (the registry name), `config_class` (a frozen dataclass of their
    hyper-parameters), `schedule` (a `mat.Schedule`: `mat.ASCENT` by default, or one of their
    own), `clean_start` (an ascent's pass 0 adds zeros, so its loss is the clean loss),
    `default_steps` (an ascent's passes when the trainer is given none), `state_names` (extra
    float32 tensors shaped like delta, e.g. MAT's moments), implement `_step(grad, scale)`, and
    may override `_init_delta(y)` (zeros) and `budget_options(budget, options)`.

    Shared options of every config that has them: `granularity` ("sample": one group per
    sample, "token": per position, "universal": one vector kept across batches) and `radius`
    ("absolute" lengths, or "relative": fractions of the clean output's norm r per group).

    Packed rows (`set_positions`: several sequences to a row, TRL's padding-free batches) make
    every per-sample group a sequence's: the hook runs the method on the unpacked view (S,
    Lmax, ...), one sequence to a row (`mat.packing`), so delta, its state, r and the ball are
    per sequence, and packs what it adds back into the rows.

    `budget=eps` (a keyword beside the method's own options) means the same for every built-in
    method: the mean per-group norm of what the hook adds is eps (eps r with a relative
    radius); at most eps for the ascent methods, whose ball it is. Each method maps it onto
    its own parameters (`budget_options`; the table: docs/guides/methods.md); an option given
    explicitly overrides the map.

    Args:
        module: the module whose output gets delta.
        seed: seeds this site's own generator (its random starts and noise).
        name: the site's name in messages and stats; None is the module's class name.
        config: a `config_class` instance, instead of the keywords.
        **options: the config's fields, and `budget`; unset ones take its defaults.
    """

    method: ClassVar[str] = ""
    config_class: ClassVar[type]
    schedule: ClassVar[Schedule] = ASCENT
    clean_start: ClassVar[bool] = True
    default_steps: ClassVar[int | None] = 3
    state_names: ClassVar[tuple[str, ...]] = ()

    def __init__(
        self,
        module: nn.Module,
        *,
        seed: int = 0,
        name: str | None = None,
        config: Any = None,
        **options: Any,
    ) -> None:
        kind = type(self).__name__
        if not isinstance(module, nn.Module):
            raise TypeError(
                f"{kind} wraps an nn.Module (e.g. nn.Embedding, nn.Linear), "
                f"got {type(module).__name__}"
            )
        # The hyper-parameters come from `config` or from the keywords (unset ones take the
        # config's defaults), never from both: a keyword beside a config would be ignored.
        options = {k: v for k, v in options.items() if v is not None}
        if config is not None and options:
            raise TypeError(
                f"{kind}: pass config= or the keyword arguments, not both "
                f"(got config and {', '.join(options)})"
            )
        if config is not None and not isinstance(config, self.config_class):
            raise TypeError(
                f"{kind}: config must be a {self.config_class.__name__}, "
                f"got {type(config).__name__}"
            )
        # Any: each method's own `config_class`, whose fields its subclass reads.
        self.config: Any = config if config is not None else self.make_config(options)
        self.module = module
        self.name = name or type(module).__name__
        # Its own generator: switching a method on never shifts the global RNG stream.
        self.generator = torch.Generator().manual_seed(seed)
        self.delta: torch.Tensor | None = None
        for state in self.state_names:
            setattr(self, state, None)
        self.t = 0  # number of updates of the current delta
        self.skipped = 0  # updates skipped because the gradient was not finite (all time)
        self._armed = False
        self._clean = False  # armed, but adds zeros: the clean pass that still yields a gradient
        self._leaf: torch.Tensor | None = None  # what the hook added; its .grad drives update()
        self._r: torch.Tensor | None = None  # r per group of the last pass: the clean norm
        self._view: torch.Tensor | None = None  # the last pass's output, for r when asked
        self._scale: torch.Tensor | None = None  # r where the radius is relative, else None
        self._padding: torch.Tensor | None = None  # the caller's mask (`set_mask`), (B, L)
        self._positions: torch.Tensor | None = None  # packed rows' position ids, (B, L)
        self._layout: Layout | None = None  # of the rows above; made at the first pass
        self._pass_layout: Layout | None = None  # the layout the last pass unpacked with
        self._pass_mask: torch.Tensor | None = None  # the mask as the last pass applied it
        self._handle = module.register_forward_hook(self._hook)

    @classmethod
    def make_config(cls, options: dict[str, Any], base: Any = None) -> Any:
        """The `config_class` instance for `options` (the method's fields, and `budget`) over
        `base` (an instance; default: the class's defaults). `budget` is mapped first, so an
        option given beside it wins; an unknown option names the valid ones.

        Args:
            options: config fields by name, and `budget`.
            base: the config the options go over; None is `config_class()`.

        >>> from mat.freelb import FreeLB
        >>> FreeLB.make_config({"budget": 0.01, "adv_lr": 0.02}).max_norm
        0.01
        """
        fields = dataclasses.asdict(base) if base is not None else {}
        return cls.config_class(**{**fields, **cls.expand_options(options)})

    @classmethod
    def expand_options(cls, options: dict[str, Any]) -> dict[str, Any]:
        """The config fields `options` set: `budget` mapped (`budget_options`), then the
        options given beside it; an unknown option names the valid ones.

        Args:
            options: config fields by name, and `budget`.

        >>> from mat.pgd import PGD
        >>> PGD.expand_options({"budget": 0.1, "norm": "l2"})
        {'eps': 0.1, 'step_size': 0.03, 'norm': 'l2'}
        """
        options = dict(options)
        valid = [f.name for f in dataclasses.fields(cls.config_class)]
        unknown = sorted(set(options) - {*valid, "budget"})
        if unknown:
            raise TypeError(
                f"{cls.__name__}: unknown option(s) {', '.join(unknown)}; "
                f"valid: {', '.join([*valid, 'budget'])}"
            )
        budget = options.pop("budget", None)
        fields: dict[str, Any] = {}
        if budget is not None:
            check_number(cls.__name__, "budget", budget)
            fields.update(cls.budget_options(float(budget), options))
        return {**fields, **options}

    @classmethod
    def budget_options(cls, budget: float, options: dict[str, Any]) -> dict[str, Any]:
        """The config fields `budget=` sets (the method's own map; `options` are the ones given
        beside it, for methods whose map depends on them). A method without one refuses it.

        Args:
            budget: the mean per-group norm of what the hook adds (eps r when relative).
            options: the options given beside it.
        """
        raise TypeError(
            f"{cls.__name__}: takes no budget= (it defines no budget_options); "
            f"set its own options instead"
        )

    # -- what the config says -----------------------------------------------------------------

    @property
    def granularity(self) -> str:
        return getattr(self.config, "granularity", "sample")

    @property
    def relative(self) -> bool:
        return getattr(self.config, "radius", "absolute") == "relative"

    @property
    def persistent(self) -> bool:
        """True when delta and its state carry over from one batch to the next."""
        return self.granularity == "universal"

    # -- arming -----------------------------------------------------------------------------

    def arm(self, clean: bool = False) -> None:
        """Start adding delta (zeros if `clean`) to the module's training-mode outputs.

        Args:
            clean: add zeros: a clean pass that still gives delta a gradient.
        """
        self._armed, self._clean, self._leaf = True, clean, None

    def disarm(self) -> None:
        """Stop perturbing: the hook returns None again."""
        self._armed, self._clean = False, False

    @contextlib.contextmanager
    def armed(self, clean: bool = False) -> Iterator[Perturbation]:
        """Armed inside the block, disarmed after it (also on an exception).

        Args:
            clean: add zeros, as `arm`'s.
        """
        self.arm(clean)
        try:
            yield self
        finally:
            self.disarm()

    def set_mask(self, mask: torch.Tensor | None) -> None:
        """Padding mask for the next forwards: 1/True where a position is real, 0 where padded.

        Its shape is the output's leading axes, e.g. (B, L) for a (B, L, D) output. Padded
        positions get no perturbation and so no gradient, and do not count in the norms.

        Args:
            mask: 1/True where a position is real, of the output's leading axes; None: none.
        """
        if mask is not None and not isinstance(mask, torch.Tensor):
            raise TypeError(f"site '{self.name}': mask must be a tensor, got {type(mask)}")
        self._clean_norms()  # the last pass's r, under the mask it ran with
        self._padding, self._layout = mask, None

    def set_positions(self, position_ids: torch.Tensor | None) -> None:
        """Position ids (B, L) of packed rows for the next forwards; None: plain rows again.

        A sequence starts at each row's first position and wherever a position id is not the
        previous one plus 1 (TRL's padding-free and packing collators restart at 0). Each
        sequence is then one sample: its own delta, norms, relative radius r, ball, random
        start and NEFTune's L. With a padding mask too, padded positions belong to no sequence.
        The output must be (B, L, features), B and L those of the ids. delta and its state
        have the unpacked shape (S, Lmax, ...), one sequence to a row; `pass_delta` the rows'.

        Args:
            position_ids: a (B, L) integer tensor, or None for plain rows.

        >>> from mat.moment import MomentPerturbation
        >>> emb = nn.Embedding(10, 4)
        >>> pert = MomentPerturbation(emb, eps=0.5)
        >>> pert.set_positions(torch.tensor([[0, 1, 2, 0, 1]]))  # two sequences, 3 and 2 long
        >>> with pert.armed():
        ...     emb(torch.tensor([[1, 2, 3, 4, 5]])).sum().backward()
        >>> pert.update(), [round(n, 4) for n in pert.delta.flatten(1).norm(dim=1).tolist()]
        (True, [0.5, 0.5])
        >>> pert.remove()
        """
        if position_ids is not None and not (
            isinstance(position_ids, torch.Tensor)
            and position_ids.ndim == 2
            and not position_ids.is_floating_point()
            and not position_ids.is_complex()
        ):
            got = (
                f"{position_ids.dtype} tensor of shape {tuple(position_ids.shape)}"
                if isinstance(position_ids, torch.Tensor)
                else type(position_ids).__name__
            )
            raise TypeError(
                f"site '{self.name}': position ids must be a (B, L) integer tensor, got {got}"
            )
        self._clean_norms()  # the last pass's r, under the rows it ran with
        self._positions, self._layout = position_ids, None

    @property
    def layout(self) -> Layout | None:
        """Where the packed rows' sequences sit (`mat.packing.Layout`); None for plain rows."""
        if self._positions is None:
            return None
        if self._layout is None:  # made lazily: set_mask and set_positions come in any order
            padding = self._padding
            if padding is not None and tuple(padding.shape) != tuple(self._positions.shape):
                raise ValueError(
                    f"site '{self.name}': padding mask of shape {tuple(padding.shape)} does not "
                    f"fit position ids of shape {tuple(self._positions.shape)}; both are the "
                    f"rows' (B, L)"
                )
            self._layout = packing.layout(self._positions, padding)
        return self._layout

    @property
    def _mask(self) -> torch.Tensor | None:
        """The mask the groups see: the caller's, or on packed rows the unpacked view's (S,
        Lmax), True where a slot holds one of the sequence's real positions."""
        lay = self.layout
        return self._padding if lay is None else lay.mask

    # -- state --------------------------------------------------------------------------------

    def reset(self) -> None:
        """Forget delta, its state and t (a new batch, for per-sample granularities)."""
        self.delta = None
        for state in self.state_names:
            setattr(self, state, None)
        self.t = 0
        self._leaf, self._view = None, None

    def update(
        self, grad_scale: float = 1.0, sync: bool = False, grad: torch.Tensor | None = None
    ) -> bool:
        """Take one step from the gradient gathered since arming or the last update.

        `grad` is that gradient when the caller computed it (`torch.autograd.grad`); by default
        it is what the last backward left on the pass's delta. `grad_scale` divides it first (an
        AMP loss scale, a loss weight), so the step sees the gradient of the unscaled objective.
        With `sync`, a universal delta's gradient is averaged over the processes of the default
        group, so every rank keeps the same delta. Returns False, changing nothing, when no
        gradient reached the site, or when the gradient is not finite (counted in `skipped`).

        Args:
            grad_scale: divides the gradient first (a loss scale, a loss weight).
            sync: average a universal delta's gradient over the default process group.
            grad: the gradient, when the caller computed it; None is the pass delta's `.grad`.
        """
        leaf, self._leaf = self._leaf, None
        if grad is None:
            if leaf is None or leaf.grad is None:
                return False
            grad = leaf.grad
        grad = grad.detach().float()
        if grad_scale != 1.0:
            grad = grad / grad_scale
        scale = self._scale
        if sync and self.persistent and dist.is_available() and dist.is_initialized():
            dist.all_reduce(grad)
            grad /= dist.get_world_size()
            if scale is not None:  # every rank's shared delta moves within the same ball
                scale = scale.clone()
                dist.all_reduce(scale)
                scale /= dist.get_world_size()
        finite = bool(torch.isfinite(grad).all())
        if not finite or (scale is not None and not bool(torch.isfinite(scale).all())):
            self.skipped += 1
            return False
        self.t += 1
        with torch.no_grad():
            self._step(grad, scale)
        return True

    @abc.abstractmethod
    def _step(self, grad: torch.Tensor, scale: torch.Tensor | None) -> None:
        """Move self.delta (in place) by the finite gradient `grad` of its t-th update; `scale`
        is r per group with a relative radius, else None. Every method defines it (a class
        without it cannot be instantiated); noise-only methods never get a gradient here."""

    def norm(self) -> float:
        """Mean norm of delta's groups (per sample, position, or whole); 0 before any forward.
        Padded positions carry no delta (the methods zero them) and count nothing."""
        if self.delta is None:
            return 0.0
        return self._mean_norms(self.delta.detach().float(), None)[0]

    @property
    def pass_delta(self) -> torch.Tensor | None:
        """What the hook added in the current pass (zeros in a clean pass, nothing on padded
        positions); None before it ran. A universal delta's is the vector added at every real
        position."""
        added = self._pass_added()
        if added is None or self._pass_layout is None or self.persistent:
            return added
        return self._pass_layout.pack(added)  # packed rows: in the rows' shape, as added

    def _pass_added(self) -> torch.Tensor | None:
        """pass_delta in the shape the groups have: on packed rows the unpacked view's."""
        if self._leaf is None:
            return None
        added = self._leaf.detach()
        if self._pass_mask is None or self.persistent:
            return added
        return added * self._pass_mask

    def added_norms(self) -> tuple[float, float]:
        """The current pass's realised size: the mean over groups (real ones: a padded position
        is no group) of the norm of what the hook added, absolute and relative to r, the clean
        output's norm over the same group. (0, 0) before a pass ran."""
        added = self._pass_added()
        if added is None:
            return 0.0, 0.0
        return self._mean_norms(added.float(), self._clean_norms())

    def _clean_norms(self) -> torch.Tensor | None:
        """r of the current pass, the clean output's norm per group: taken when first asked
        (or before the mask or rows it ran under change), then the pass's output let go."""
        if self._r is None and self._view is not None:
            self._r = self._scale_of(self._view)
            self._view = None
        return self._r

    def _mean_norms(self, x: torch.Tensor, r: torch.Tensor | None) -> tuple[float, float]:
        dims = group_dims(self.granularity, x.ndim)
        norms = group_norm(x, dims)
        relative = norms / r if r is not None else torch.zeros_like(norms)
        mask = self._pass_mask
        if mask is None or self.persistent or mask.ndim != x.ndim:
            return float(norms.mean()), float(relative.mean())
        # A group counts when it has a real entry: a padded position (token) or an all-padded
        # sample is no group.
        weight = (mask.expand_as(x).sum(dim=dims, keepdim=True) > 0).float()
        real = weight.sum().clamp_min(1.0)
        return float((norms * weight).sum() / real), float((relative * weight).sum() / real)

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue the exact same trajectory."""

        def cpu(x: torch.Tensor | None) -> torch.Tensor | None:
            return None if x is None else x.detach().cpu().clone()

        state: dict[str, Any] = {
            "config": dataclasses.asdict(self.config),
            "delta": cpu(self.delta),
        }
        state.update({k: cpu(getattr(self, k)) for k in self.state_names})
        state.update(t=self.t, skipped=self.skipped, generator=self.generator.get_state())
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what `state_dict()` returned; the config must match this site's.

        Args:
            state: what `state_dict()` returned (here or on another run).
        """
        saved = dict(state.get("config", {}))
        mine = dataclasses.asdict(self.config)
        # A state carries every field of its config: a missing one is refused, not guessed,
        # since its default may not be what the saving code did.
        missing = sorted(set(mine) - set(saved))
        if missing:
            raise ValueError(
                f"site '{self.name}': the saved {type(self).__name__} state lacks config "
                f"field(s) {', '.join(missing)}; a state holds every field of "
                f"{self.config_class.__name__}"
            )
        for key, value in saved.items():
            if isinstance(value, list):
                saved[key] = tuple(value)
        if saved != mine:
            diff = sorted(k for k in set(saved) | set(mine) if saved.get(k) != mine.get(k))
            raise ValueError(
                f"site '{self.name}': saved state was made with a different config "
                f"(differs in: {', '.join(diff)}); saved {saved}, this site {mine}"
            )
        self.delta = state["delta"]
        for key in self.state_names:
            setattr(self, key, state[key])
        self.t, self.skipped = int(state["t"]), int(state["skipped"])
        self.generator.set_state(state["generator"])
        self._leaf = None

    def remove(self) -> None:
        """Detach the hook: the module is exactly as it was before wrapping."""
        self._handle.remove()
        self.disarm()

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r}, {self.config})"

    # -- the hook -------------------------------------------------------------------------------

    def _hook(self, module: nn.Module, args: Any, output: Any) -> Any:
        if not (self._armed and module.training):
            return None  # an exact no-op
        y, rebuild = split_output(output, self.name, self.module, type(self).__name__)
        # Packed rows: the method sees one sequence to a row, so its per-sample groups are
        # sequences; what it adds is packed back (a gather: the gradient reaches the leaf).
        self._pass_layout = lay = self._layout_for(y)
        view = y if lay is None else lay.unpack(y)
        # r scales the step with a relative radius; otherwise only StepStats asks for it (once a
        # step, `added_norms`), so it is taken then: per pass a norm over y fewer, and a copy of y
        # (under a padding mask or in half precision).
        self._view, self._r = view.detach(), None
        self._scale = self._clean_norms() if self.relative else None
        self._pass_mask = None if self._mask is None else self._mask_for(view)
        leaf = self._added(view)
        added = leaf if self._pass_mask is None else leaf * self._pass_mask
        if lay is not None:
            added = lay.pack(added)
        return rebuild(self._base(y) + added.to(y.dtype))

    def _layout_for(self, y: torch.Tensor) -> Layout | None:
        """The packed rows' layout, checked against the output: None for plain rows."""
        lay = self.layout
        if lay is not None and (y.ndim < 3 or tuple(y.shape[:2]) != lay.rows):
            raise ValueError(
                f"site '{self.name}': {type(self).__name__} cannot treat packed sequences as "
                f"samples here: position ids {lay.rows} need an output (B, L, features) with "
                f"those leading axes, got {tuple(y.shape)}; give positions only for per-token "
                f"sites (the input embeddings), or leave them out for this one"
            )
        return lay

    def _base(self, y: torch.Tensor) -> torch.Tensor:
        """What delta is added to: the output itself (R3F may detach it, as fairseq does)."""
        return y

    def _added(self, y: torch.Tensor) -> torch.Tensor:
        """The tensor added to y in this pass: a leaf whose gradient `update()` reads; later
        forwards before `update()` reuse it (noise-only methods draw afresh instead)."""
        shape = self.shape_for(y)
        if self._leaf is not None:
            if self._leaf.shape != shape:
                raise ValueError(
                    f"site '{self.name}': the module ran again with output shape "
                    f"{tuple(y.shape)}, which does not fit the delta {tuple(self._leaf.shape)} "
                    f"of this pass; one site perturbs one output shape per pass"
                )
            return self._leaf
        if self.delta is None:
            self._init_state(y)
        elif self.delta.shape != shape:
            raise ValueError(
                f"site '{self.name}': output shape {tuple(y.shape)} does not fit the current "
                f"delta {tuple(self.delta.shape)}; call reset() when a new batch starts "
                f"(AdversarialTrainer.step does) or use granularity='universal'"
            )
        elif self.delta.device != y.device:  # e.g. state loaded on CPU, model on a GPU
            self.delta = self.delta.to(y.device)
            for key in self.state_names:
                setattr(self, key, getattr(self, key).to(y.device))
        assert self.delta is not None  # made by _init_state, or checked above
        base = torch.zeros_like(self.delta) if self._clean else self.delta.detach().clone()
        self._leaf = base.requires_grad_(True)
        return self._leaf

    def _init_state(self, y: torch.Tensor) -> None:
        self.delta = self._init_delta(y)
        for key in self.state_names:
            setattr(self, key, torch.zeros_like(self.delta))
        self.t = 0

    def _init_delta(self, y: torch.Tensor) -> torch.Tensor:
        """A fresh delta for output y (float32 on y's device); zeros unless a method says."""
        return torch.zeros(self.shape_for(y), dtype=torch.float32, device=y.device)

    def draw(self, shape: torch.Size, kind: str, device: torch.device) -> torch.Tensor:
        """Standard normal or U(-1, 1) noise, drawn on the CPU from this site's generator (the
        same seed gives the same draws on every device) and moved to `device`.

        Args:
            shape: the noise's shape.
            kind: "normal", or anything else for U(-1, 1).
            device: where the noise goes.
        """
        if kind == "normal":
            noise = torch.randn(shape, generator=self.generator)
        else:
            noise = torch.rand(shape, generator=self.generator).mul_(2.0).sub_(1.0)
        return noise.to(device)

    def entries(self, x: torch.Tensor) -> float | torch.Tensor:
        """n, the entries of each group that a size 1 / sqrt(n) spreads over (NEFTune's L d, a
        group's RMS r / sqrt(n)): all of them, padding included (as Hugging Face's NEFTune
        counts), or on packed rows each sequence's own real entries, L_s d, not the view's Lmax d.

        Args:
            x: a tensor of the pass's (unpacked) output shape.

        >>> from mat.neftune import NEFTune
        >>> pert = NEFTune(nn.Embedding(10, 4))
        >>> pert.entries(torch.zeros(2, 3, 4))
        12.0
        >>> pert.remove()
        """
        dims = group_dims(self.granularity, x.ndim)
        if self.layout is None:  # as `masked` sees the rows: packed or not
            return float(math.prod(x.shape[d] for d in dims))
        real = self.masked(torch.ones_like(x, dtype=torch.float32))
        return real.sum(dim=dims, keepdim=True).clamp_min(1.0)

    def shape_for(self, y: torch.Tensor) -> torch.Size:
        """delta's shape for output y: y's own, or its feature axis for a universal delta.

        Args:
            y: the site's output (unpacked on packed rows).
        """
        return y.shape[-1:] if self.persistent else y.shape

    def _scale_of(self, y: torch.Tensor) -> torch.Tensor:
        """r: the clean output's norm per group, padding left out, detached (relative radius)."""
        x = y.detach().float()
        if self._mask is not None:
            x = x * self._mask_for(y)
        tiny = torch.finfo(torch.float32).tiny  # an all-zero group gets no room to move
        if not self.persistent:
            return group_norm(x, group_dims(self.granularity, x.ndim)).clamp_min(tiny)
        norms = torch.linalg.vector_norm(x, dim=-1)  # one per position
        real = norms.numel() if self._mask is None else self._mask.float().sum().clamp_min(1.0)
        return (norms.sum() / real).clamp_min(tiny)

    def masked(self, x: torch.Tensor) -> torch.Tensor:
        """x with padded positions zeroed (per-batch deltas only; a universal one has none).

        Args:
            x: a tensor of the pass's (unpacked) output shape.
        """
        if self._mask is None or self.persistent:
            return x
        return x * self._mask_for(x)

    def _mask_for(self, y: torch.Tensor) -> torch.Tensor:
        """The mask with trailing singleton axes, checked against the output's leading axes."""
        mask = self._mask
        assert mask is not None  # every caller checks `self._mask is not None` first
        lead = tuple(y.shape[: mask.ndim])
        if mask.ndim >= y.ndim or tuple(mask.shape) != lead:
            raise ValueError(
                f"site '{self.name}': padding mask of shape {tuple(mask.shape)} does not fit "
                f"output of shape {tuple(y.shape)}; it must equal the output's leading axes, "
                f"e.g. {tuple(y.shape[:-1])}"
            )
        mask = mask.to(device=y.device, dtype=torch.float32)
        return mask.reshape(*mask.shape, *([1] * (y.ndim - mask.ndim)))


def split_output(
    output: Any, site: str, module: nn.Module, who: str
) -> tuple[torch.Tensor, Callable[[torch.Tensor], Any]]:
    """The embedding inside a site's output (the tensor, or a tuple's first element), and how
    to put a changed one back; `who` (a method, "the attack") is named in the errors.

    Args:
        output: what the site's module returned.
        site: the site's name, for the errors.
        module: the site's module, for the errors.
        who: what perturbs it, for the errors.

    >>> y, rebuild = split_output((torch.ones(2), "extra"), "txt", nn.Identity(), "MAT")
    >>> rebuild(y * 2)
    (tensor([2., 2.]), 'extra')
    """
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
            f"site '{site}': {type(module).__name__} returned {type(output).__name__}; {who} "
            f"needs a floating-point tensor, or a tuple whose first element is one (the output "
            f"of nn.Embedding, nn.Linear)"
        )
    if not y.is_floating_point():
        raise TypeError(
            f"site '{site}': {type(module).__name__} returned a {y.dtype} tensor; {who} "
            f"perturbs floating-point embeddings (float32, float16, bfloat16, ...), e.g. "
            f"nn.Embedding's output, not token ids"
        )
    return y, rebuild
