"""A third-party method with a schedule of its own: VAT (Miyato et al., TPAMI 2018).

Virtual adversarial training finds the direction that most changes the prediction by power
iteration: start from a random unit direction d, scaled to a tiny length xi; take the gradient
of KL(p_clean || p(x + xi d)) with respect to the perturbation; normalise it; repeat; then
perturb by eps along the result and add alpha * KL(p_clean || p(x + eps d)) to the task loss
(the clean prediction held fixed). Neither mat's ascent nor SMART's schedule does this: the
probes rescale to xi, the KL is one-sided, and the clean pass's loss and the final term share
one backward. Written as a user would, with mat's public API only.
"""

import dataclasses

import torch.nn.functional as F

import encoders
import mat
from mat.update import group_dims, group_norm


@dataclasses.dataclass(frozen=True)
class VATConfig:
    eps: float = 1.0  # the final perturbation's length per group
    xi: float = 1e-6  # the probes' length (VAT's finite-difference step)
    iterations: int = 1  # power iterations (VAT's K; 1 suffices in the paper)
    weight: float = 1.0  # alpha, the KL term's weight
    granularity: str = "sample"

    def __post_init__(self):
        if not (self.eps > 0 and self.xi > 0 and self.weight >= 0):
            raise ValueError(f"VAT config: eps and xi must be > 0, weight >= 0; got {self}")
        if not (isinstance(self.iterations, int) and self.iterations >= 1):
            raise ValueError(f"VAT config: iterations must be an int >= 1, got {self.iterations}")


def kl_from_clean(logits, clean_logits):
    """KL(p_clean || p), per row, summed: each sample's probe sees its own KL."""
    p_clean = F.log_softmax(clean_logits.detach().float(), -1)
    p = F.log_softmax(logits.float(), -1)
    return (p_clean.exp() * (p_clean - p)).sum()


@dataclasses.dataclass(frozen=True)
class VATSchedule(mat.Schedule):
    """Clean forward; `iterations` probes (delta-only gradients); a final forward; one backward
    of clean loss + weight * KL(clean || final) / rows."""

    name = "vat"
    options = ()
    iterations: int = 1
    weight: float = 1.0

    def configure(self, sites, given):
        mat.schedule.refuse_unknown(self, sites, given)
        return dataclasses.replace(
            self,
            iterations=mat.schedule.common(sites, "config.iterations", "iterations"),
            weight=mat.schedule.common(sites, "config.weight", "weights"),
        )

    @property
    def needs_logits(self):
        return True

    def run(self, trainer, closure):
        for pert in trainer.sites.values():
            pert.disarm()
        loss, clean_logits = trainer.forward(closure, need_logits=True)
        done = mat.Passes(losses=[float(loss.detach())], clean=True)
        for _ in range(self.iterations):
            for pert in trainer.sites.values():
                pert.arm()
            with trainer.no_sync(), trainer.frozen_bn():
                probe_loss, logits = trainer.forward(closure, need_logits=True)
                trainer.ascend(kl_from_clean(logits, clean_logits))
            done.losses.append(float(probe_loss.detach()))
        for pert in trainer.sites.values():
            pert.arm()
        with trainer.frozen_bn():
            adv_loss, logits = trainer.forward(closure, need_logits=True)
        done.norms = trainer.norms()
        rows = logits.numel() // logits.shape[-1]
        kl = kl_from_clean(logits, clean_logits) / rows
        done.kls.append(float(kl.detach()))
        done.losses.append(float(adv_loss.detach()))
        trainer.backward(loss + self.weight * kl, 1.0)
        return done


class VAT(mat.Perturbation):
    """VAT's perturbation: a random start of length xi, each update the normalised gradient
    at length xi, the last one at length eps."""

    method = "demo-vat"
    config_class = VATConfig
    schedule = VATSchedule()
    default_steps = None

    def _init_delta(self, y):
        d = self.masked(self.draw(self.shape_for(y), "normal", y.device))
        return self._unit(d) * self.config.xi

    def _step(self, grad, scale):
        last = self.t >= self.config.iterations
        self.delta.copy_(self._unit(grad) * (self.config.eps if last else self.config.xi))

    def _unit(self, x):
        dims = group_dims(self.config.granularity, x.ndim)
        return x / group_norm(x, dims).clamp_min(1e-12)


@encoders.hookimpl
def register_perturbations(register):
    register("demo-vat", VAT, description="VAT's power iteration (example plugin, own schedule)")
