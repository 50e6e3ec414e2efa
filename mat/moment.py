"""MomentPerturbation: MAT, the paper's moment-based adversarial perturbation, on any module."""

from __future__ import annotations

import torch
from torch import nn

from mat.config import MomentConfig
from mat.perturbation import Perturbation
from mat.update import group_dims, group_norm, moment_update_, project_


class MomentPerturbation(Perturbation):
    """Adds a moment-based adversarial perturbation delta to a module's output.

    The hook and its guarantees are `Perturbation`'s: training mode and armed only, the module
    untouched, delta and its moments m and v in float32 outside the model.

    The update (`update()`, after a backward) is the paper's, exactly (see `mat.update`):
    Adam-style moments with bias correction by the number of updates, then a step of length
    `step_size` (alpha) along D_t / ||D_t||_F and a projection onto the ball of radius `eps`.
    Because the step is normalised, `lr` (the paper's eta) cancels; it is kept so the maths
    reads like the paper. The hyper-parameters are `MomentConfig`'s (defaults: eps 1.0,
    step_size 1.0, lr 1.0, betas (0.9, 0.999), eps_div 1e-8, granularity "sample", init_std
    0, radius "absolute", direction "moment"): pass them as keywords or as one `config=`, not
    both; `budget=eps` sets eps and step_size both. `direction="random"` is a control: the
    same norms, random directions (the registry's `random`). With `radius="relative"`, eps and
    step_size are fractions of the norm of the module's clean output per group (a sample's, a
    position's), so the model cannot escape the perturbation by scaling its embeddings up.

    Args:
        module: the module whose output gets delta.
        eps: the ball's radius.
        step_size: alpha, each step's length.
        lr: eta, the paper's (it cancels).
        betas: rho1, rho2, the moments' smoothing.
        eps_div: inside sqrt(v_hat + eps_div).
        granularity: "sample", "token" or "universal" (one delta kept across batches).
        init_std: when > 0, a fresh delta starts at N(0, init_std^2), projected into the ball.
        radius: "absolute", or "relative": eps and step_size are fractions of r.
        direction: "moment", or "random": the control.
        budget: sets eps and step_size both.
        seed: seeds the site's own generator (init_std's start, the control's directions).
        name: the site's name in messages and stats; None is the module's class name.
        config: a `MomentConfig`, instead of the keywords.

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

    method = "moment"
    config_class = MomentConfig
    state_names = ("m", "v")
    m: torch.Tensor | None  # the first moment, shaped like delta: set by Perturbation's state code
    v: torch.Tensor | None  # the second moment, likewise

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
        budget: float | None = None,
        seed: int = 0,
        name: str | None = None,
        config: MomentConfig | None = None,
    ) -> None:
        super().__init__(
            module,
            seed=seed,
            name=name,
            config=config,
            eps=eps,
            step_size=step_size,
            lr=lr,
            betas=betas,
            eps_div=eps_div,
            granularity=granularity,
            init_std=init_std,
            radius=radius,
            direction=direction,
            budget=budget,
        )

    @classmethod
    def budget_options(cls, budget: float, options: dict) -> dict:
        """The ball and the step: eps = step_size = budget (one step reaches the ball's edge,
        as the paper's unit step does its unit ball).

        Args:
            budget: the radius eps (a fraction of r when relative).
            options: the options given beside it (none changes the map).
        """
        return {"eps": budget, "step_size": budget}

    def _step(self, grad: torch.Tensor, scale: torch.Tensor | None) -> None:
        delta, m, v = self.delta, self.m, self.v
        # update() steps only after a forward made them
        assert delta is not None and m is not None and v is not None
        moment_update_(delta, m, v, grad, self.t, self.config, scale)
        if self.config.direction == "random":
            self._randomise_direction()

    def _randomise_direction(self) -> None:
        """The control: delta's norm per group kept, its direction drawn at random (on the CPU
        from this site's generator, so the same seed gives the same draws on any device)."""
        delta = self.delta
        assert delta is not None  # called from _step, after a forward made it
        dims = group_dims(self.config.granularity, delta.ndim)
        noise = self.masked(self.draw(delta.shape, "normal", delta.device))
        tiny = torch.finfo(noise.dtype).tiny
        length = group_norm(delta, dims)
        delta.copy_(noise.div_(group_norm(noise, dims).clamp_min(tiny)).mul_(length))

    def _init_delta(self, y: torch.Tensor) -> torch.Tensor:
        if not self.config.init_std > 0:
            return super()._init_delta(y)  # zeros: the paper, HLSM-MAT, DialMAT
        # N(0, init_std^2), projected into the ball.
        delta = self.draw(self.shape_for(y), "normal", y.device) * self.config.init_std
        if self._mask is not None and not self.persistent:
            delta = delta * self._mask_for(y).float()
        eps = self.config.eps if self._scale is None else self._scale * self.config.eps
        project_(delta, eps, group_dims(self.config.granularity, delta.ndim))
        return delta
