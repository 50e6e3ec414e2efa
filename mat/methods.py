"""Perturbation methods by name: `create_perturbation("freelb", module, adv_lr=0.1)`.

The one registry of methods, `METHODS`: an instance of the one `Registry` class
(`mat.shared.registry`), holding mat's built-ins and those `register_perturbation` adds in-process.
Third-party methods come from pluggy plugins in the entry-point group `dialmat.perturbations`:
importing `encoders.perturbations` (`policies` looks methods up through it) adds the plugin
manager as a source of this same registry, so `mat` itself needs torch alone.

>>> list_perturbations()[:4]
['fgm', 'freelb', 'moment', 'neftune']
>>> pert = create_perturbation("pgd", nn.Linear(3, 3), eps=0.1)
>>> type(pert).__name__, pert.config.eps
('PGD', 0.1)
>>> pert.remove()
"""

from __future__ import annotations

import dataclasses
import importlib.metadata
import inspect
from collections.abc import Callable
from typing import Any

from torch import nn

from mat.freelb import FreeLB
from mat.moment import MomentPerturbation
from mat.neftune import NEFTune
from mat.perturbation import Perturbation
from mat.pgd import FGM, PGD
from mat.r3f import R3F
from mat.shared.registry import (
    Entry,
    RegistrationError,
    Registry,
    UnknownNameError,
    require_callable,
)
from mat.smart import SMART

ENTRY_POINT_GROUP = "dialmat.perturbations"  # where encoders.perturbations finds plugins


class MethodRegistrationError(RegistrationError):
    """A method registered wrongly (a built-in's name, a class with abstract methods left)."""


class UnknownPerturbation(UnknownNameError):
    """A method name nothing registered."""


class Method(Entry):
    """One registered method: its `factory` `(module, *, seed, name, **options) -> Perturbation`
    (the entry's value) and its `source`: "mat" for the built-ins, "register_perturbation" for
    one added in-process, else the plugin that registered it."""

    @property
    def factory(self) -> Callable[..., Perturbation]:
        return self.value

    @property
    def source(self) -> str:
        return self.plugin

    @property
    def schedule(self) -> str:
        """The name of a class factory's schedule ("?" for other factories)."""
        return getattr(getattr(self.factory, "schedule", None), "name", "?")


class RandomDirection(MomentPerturbation):
    """MAT's control: the moment update's norms along random directions (`direction="random"`).

    Its config is MAT's with `direction="random"`, set by this class for the `random` method:
    `make_config` (which the run config uses too) sets it and refuses `direction` among the
    options.

    >>> RandomDirection(nn.Linear(2, 2)).config.direction
    'random'
    >>> RandomDirection.make_config({"budget": 0.1}).direction
    'random'
    """

    method = "random"

    def __init__(self, module: nn.Module, *, config: Any = None, **options: Any) -> None:
        if getattr(config, "direction", "random") != "random":
            raise TypeError(
                f"perturbation 'random' runs direction='random'; its config has "
                f"direction={config.direction!r} (use 'moment' for MAT itself)"
            )
        super().__init__(module, config=config, **options)

    @classmethod
    def make_config(cls, options: dict[str, Any], base: Any = None) -> Any:
        if "direction" in options:
            raise TypeError("perturbation 'random' sets direction='random' itself; leave it out")
        return dataclasses.replace(super().make_config(options, base=base), direction="random")


def _check(entry: Entry) -> None:
    require_callable(entry)
    if entry.name in BUILTINS and entry.plugin != "mat":
        raise ValueError(f"{entry.name!r} is a built-in method of mat; pick another name")
    missing = sorted(getattr(entry.value, "__abstractmethods__", ()))
    if inspect.isclass(entry.value) and missing:  # it would fail only when a run builds it
        raise TypeError(
            f"its class {entry.value.__name__} does not implement {', '.join(missing)} "
            "(mat.Perturbation's abstract methods)"
        )


METHODS = Registry(
    "perturbation",
    check=_check,
    errors=(MethodRegistrationError, UnknownPerturbation),
    entry=Method,
)
BUILTINS = {
    "moment": (MomentPerturbation, "MAT: moment-based adversarial steps (the paper)"),
    "freelb": (FreeLB, "FreeLB: K ascent passes from a random start (Zhu et al. 2020)"),
    "pgd": (PGD, "PGD: signed or L2-normalised projected ascent"),
    "fgm": (FGM, "FGM: one L2-normalised step of length eps (K=2)"),
    "smart": (SMART, "SMART/ALUM: one step on the KL to the clean logits (Jiang 2020)"),
    "r3f": (R3F, "R3F: noise and a symmetric KL to the clean logits (Aghajanyan 2021)"),
    "neftune": (NEFTune, "NEFTune: uniform noise alpha/sqrt(L*d) (Jain et al. 2024)"),
    "random": (RandomDirection, "MAT's norms along random directions (a control)"),
}
for _name, (_factory, _description) in BUILTINS.items():
    METHODS.register(_name, _factory, description=_description, plugin="mat")


def register_perturbation(
    name: str, factory: Callable[..., Perturbation], *, description: str = ""
) -> None:
    """Add a method under `name`, for this process (plugins use the entry-point group)."""
    if not callable(factory):
        raise TypeError(f"perturbation {name!r}: factory must be callable, got {factory!r}")
    if name in METHODS.names():
        raise ValueError(f"perturbation {name!r} is registered already; pick another name")
    METHODS.register(name, factory, description=description, plugin="register_perturbation")


def unregister_perturbation(name: str) -> None:
    """Remove a method `register_perturbation` added (built-ins and plugins' stay)."""
    if name not in METHODS.names() or METHODS.get(name).plugin != "register_perturbation":
        raise KeyError(f"perturbation {name!r} was not added by register_perturbation")
    METHODS.unregister(name)


def list_perturbations() -> list[str]:
    """Every method's name, sorted: the built-ins, registered ones and plugins'."""
    return METHODS.names()


def get_method(name: str) -> Method:
    """The registration of `name`; an unknown one names close matches and every method."""
    try:
        return METHODS.get(name)  # type: ignore[return-value]
    except UnknownPerturbation as exc:
        hint = _unloaded_plugins()
        if not hint:
            raise
        raise UnknownPerturbation(f"{exc}{hint}") from None


def _unloaded_plugins() -> str:
    """A hint when plugin distributions are installed but the layer that loads them is not
    (mat needs torch alone, so it reads no entry points itself)."""
    if METHODS.sources:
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
    name: str, module: nn.Module, *, seed: int = 0, site: str | None = None, **options: Any
) -> Perturbation:
    """A `name` perturbation on `module`'s output with the method's `options`; `site`
    the name errors and the trainer use, `seed` its own generator's."""
    pert = get_method(name).factory(module, seed=seed, name=site, **options)
    if not isinstance(pert, Perturbation):
        raise TypeError(
            f"perturbation {name!r}: its factory returned {type(pert).__name__}, "
            f"not a mat.Perturbation"
        )
    return pert
