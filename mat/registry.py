"""Perturbation methods by name: `create_perturbation("freelb", module, adv_lr=0.1)`.

The built-ins are registered here; `register_perturbation` adds one in-process. Third-party
methods come from pluggy plugins in the entry-point group `dialmat.perturbations`, through the
same plugin manager as encoders (`encoders.perturbations`): that layer hands mat a *source* of
extra names when it is imported (`policies` looks methods up through it), so `mat` itself needs
torch alone. This is the one registry of methods: every lookup, the plugin layer's included,
ends in `get_method` here.

>>> list_perturbations()[:4]
['fgm', 'freelb', 'moment', 'neftune']
>>> pert = create_perturbation("pgd", nn.Linear(3, 3), eps=0.1)
>>> type(pert).__name__, pert.config.eps
('PGD', 0.1)
>>> pert.remove()
"""

from __future__ import annotations

import difflib
import importlib.metadata
from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass
from typing import Any

from torch import nn

from mat.freelb import FreeLB
from mat.moment import MomentPerturbation
from mat.neftune import NEFTune
from mat.perturbation import Perturbation
from mat.pgd import FGM, PGD
from mat.r3f import R3F
from mat.smart import SMART

ENTRY_POINT_GROUP = "dialmat.perturbations"  # where encoders.perturbations finds plugins


class UnknownPerturbation(KeyError):
    """A method name nothing registered."""

    def __str__(self) -> str:  # KeyError would quote the whole message
        return str(self.args[0])


@dataclass(frozen=True)
class Method:
    """One registered method: a factory `(module, *, seed, name, **config) -> Perturbation`."""

    name: str
    factory: Callable[..., Perturbation]
    description: str = ""
    source: str = "mat"  # "mat" for the built-ins, else the plugin that registered it

    @property
    def schedule(self) -> str:
        """The name of a class factory's schedule ("?" for other factories)."""
        return getattr(getattr(self.factory, "schedule", None), "name", "?")


class RandomDirection(MomentPerturbation):
    """MAT's control: the moment update's norms along random directions (`direction="random"`).

    >>> RandomDirection(nn.Linear(2, 2)).config.direction
    'random'
    """

    method = "random"

    def __init__(self, module: nn.Module, **config: Any) -> None:
        if "direction" in config:
            raise TypeError("perturbation 'random' sets direction='random' itself; leave it out")
        super().__init__(module, direction="random", **config)


BUILTINS = {
    m.name: m
    for m in (
        Method("moment", MomentPerturbation, "MAT: moment-based adversarial steps (the paper)"),
        Method("freelb", FreeLB, "FreeLB: K ascent passes from a random start (Zhu et al. 2020)"),
        Method("pgd", PGD, "PGD: signed or L2-normalised projected ascent"),
        Method("fgm", FGM, "FGM: one L2-normalised step of length eps (K=2)"),
        Method("smart", SMART, "SMART/ALUM: one step on the KL to the clean logits (Jiang 2020)"),
        Method("r3f", R3F, "R3F: noise and a symmetric KL to the clean logits (Aghajanyan 2021)"),
        Method("neftune", NEFTune, "NEFTune: uniform noise alpha/sqrt(L*d) (Jain et al. 2024)"),
        Method("random", RandomDirection, "MAT's norms along random directions (a control)"),
    )
}
_registered: dict[str, Method] = {}
_sources: list[Callable[[], Mapping[str, Method]]] = []


def register_perturbation(
    name: str, factory: Callable[..., Perturbation], *, description: str = ""
) -> None:
    """Add a method under `name`, for this process (plugins use the entry-point group)."""
    if not callable(factory):
        raise TypeError(f"perturbation {name!r}: factory must be callable, got {factory!r}")
    if name in _methods():
        raise ValueError(f"perturbation {name!r} is registered already; pick another name")
    _registered[name] = Method(name, factory, description, source="register_perturbation")


def unregister_perturbation(name: str) -> None:
    """Remove a method `register_perturbation` added (built-ins and plugins' stay)."""
    if name not in _registered:
        raise KeyError(f"perturbation {name!r} was not added by register_perturbation")
    del _registered[name]


def add_source(source: Callable[[], Mapping[str, Method]]) -> None:
    """Let `source()` add methods (the plugin layer does, once); it is asked on each lookup."""
    if source not in _sources:
        _sources.append(source)


def list_perturbations() -> list[str]:
    """Every method's name, sorted: the built-ins, registered ones and plugins'."""
    return sorted(_methods())


def get_method(name: str) -> Method:
    """The registration of `name`; an unknown one names close matches and every method."""
    methods = _methods()
    if name not in methods:
        raise UnknownPerturbation(unknown_name("perturbation", name, methods) + _unloaded_plugins())
    return methods[name]


def unknown_name(kind: str, name: str, names: Collection[str]) -> str:
    """The one wording of an unknown name in dialmat, lm-eval's; `encoders.shared.registry`
    words its registries' (encoders, tasks, variants, presets) the same way, and a test holds
    the two to it (mat cannot import that torch-free layer's code, nor it mat's).

    >>> unknown_name("perturbation", "freelbb", ["freelb", "pgd"])
    "Unknown perturbation 'freelbb'. Did you mean: freelb? Available: freelb, pgd"
    """
    close = difflib.get_close_matches(name, list(names), n=3, cutoff=0.5)
    hint = f" Did you mean: {', '.join(close)}?" if close else ""
    return f"Unknown {kind} {name!r}.{hint} Available: {', '.join(sorted(names))}"


def _unloaded_plugins() -> str:
    """A hint when plugin distributions are installed but the layer that loads them is not
    (mat needs torch alone, so it reads no entry points itself)."""
    if _sources:
        return ""
    try:
        found = importlib.metadata.entry_points(group=ENTRY_POINT_GROUP)
    except Exception:  # a broken environment's metadata: no hint rather than a second error
        return ""
    dists = sorted({getattr(ep.dist, "name", None) or ep.value for ep in found})
    if not dists:
        return ""
    return (
        f". Installed plugin distributions ({', '.join(dists)}) register methods through "
        f"dialmat's plugin layer, which mat alone does not load: `import encoders.perturbations` "
        f"first"
    )


def create_perturbation(
    name: str, module: nn.Module, *, seed: int = 0, site: str | None = None, **config: Any
) -> Perturbation:
    """A `name` perturbation on `module`'s output; `config` is the method's options, `site`
    the name errors and the trainer use, `seed` its own generator's."""
    pert = get_method(name).factory(module, seed=seed, name=site, **config)
    if not isinstance(pert, Perturbation):
        raise TypeError(
            f"perturbation {name!r}: its factory returned {type(pert).__name__}, "
            f"not a mat.Perturbation"
        )
    return pert


def _methods() -> dict[str, Method]:
    found = {**BUILTINS, **_registered}
    for source in _sources:
        for name, method in source().items():
            found.setdefault(name, method)  # the plugin layer reports clashes itself
    return found
