"""What adversarial training exists to buy: the performer's accuracy under attack in embedding
space, measured on expert demos.

Teacher-forced, on a split's expert demos: each demo's frames, instruction and answers go in as
in validation (the same answers shown every time), and a step counts as right when the action
head's argmax is the expert's action. Under attack, `mat.attack.robust_accuracy` perturbs the
outputs of named input projections (`txt`, `ans`, `img`, `act`: every performer has all four,
with or without MAT, so arms that trained differently are attacked at the same places) with L2
PGD in a per-sample ball of radius eps r, r the norm of the sample's clean output at that site
(padding counts nothing), from zero, `steps` steps of 2.5 eps / steps. A step is robust at a
radius when it is right at the clean point and after every iterate.

Each demo's outcome is counted, not averaged, so that the paired statistics can take one value
per demo (its fraction of robust steps, as SR takes one value per episode): `DemoRobustness`
holds the demo's real steps, its clean right steps and, per site set and radius, its robust
steps.

>>> from policies.config import TINY_ENCODERS, PolicyConfig
>>> from policies.data import Demo, Vocab
>>> import numpy as np
>>> from policies.features import FeatureTables
>>> from policies.policy import Performer, PolicySpec
>>> config = PolicyConfig(**TINY_ENCODERS, d_model=16, heads=2, ff=32, layers=1)
>>> spec = PolicySpec("dialmat", config, ("left", "right", "stop"), (), Vocab.build(["go"]),
...                   (56, 56, 3))
>>> torch.manual_seed(0) and None
>>> performer = Performer(spec)
>>> frames = np.zeros((3, 56, 56, 3), np.uint8)
>>> demos = [Demo("a:0", "go", (), frames, (0, 1, 2), (-1, -1, -1))]
>>> source = FeatureTables(performer.featurizer, demos)  # computed here, no cache folder
>>> out = demo_robustness(performer, demos, source, {"all": ("txt", "ans", "img", "act")},
...                       radii=(0.01, 0.1), steps=2)
>>> out[0].key, out[0].steps, all(r <= out[0].clean for r in out[0].robust["all"])
('a:0', 3, True)

`robustness` is what an evaluation file keeps: the attack and every demo's counts.

>>> block = robustness(performer, demos, source, radii=(0.01,))
>>> block["attack"]["sets"]["mat"], sorted(block["demos"][0])  # DialMAT: MAT on all four
(['txt', 'ans', 'img', 'act'], ['clean', 'key', 'robust', 'steps'])
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass

import torch

import mat
from policies.batch import IGNORE, choose_answers
from policies.config import MAT_SITES
from policies.data import Demo
from policies.features import FeatureSource
from policies.policy import Performer
from policies.train import make_batch, validation_generator

ALL = "all"  # the site set of every input projection
OWN = "mat"  # the site set of the variant's own MAT sites


@dataclass(frozen=True)
class DemoRobustness:
    """One demo's teacher-forced outcome: its real steps, how many the clean model gets right,
    and per site set, per radius, how many stay right under attack."""

    key: str
    steps: int
    clean: int
    robust: dict[str, list[int]]  # set name -> per radius

    def to_dict(self) -> dict:
        return asdict(self)


def site_sets(mat_sites: Sequence[str]) -> dict[str, tuple[str, ...]]:
    """The attacked sets of a variant: all four input projections, and its MAT sites when it
    has any (a baseline and w/o MAT have none: `ALL` alone).

    Args:
        mat_sites: the variant's MAT sites; empty for none.

    >>> site_sets(("act",))
    {'all': ('txt', 'ans', 'img', 'act'), 'mat': ('act',)}
    >>> site_sets(())
    {'all': ('txt', 'ans', 'img', 'act')}
    """
    sets = {ALL: tuple(MAT_SITES)}
    if mat_sites:
        sets[OWN] = tuple(mat_sites)
    return sets


def demo_robustness(
    performer: Performer,
    demos: Sequence[Demo],
    source: FeatureSource,
    sets: Mapping[str, Sequence[str]],
    radii: Sequence[float],
    steps: int = 3,
    batch_size: int = 64,
    answer_rate: float = 0.5,
    answer_seed: int = 0,
) -> list[DemoRobustness]:
    """Each demo's clean and robust step counts (see the module docstring), in `demos` order.

    `sets` maps a name to the sites attacked together (a set equal to another one is attacked
    once); `radii` are fractions of each sample's clean norm r at each site, all > 0. The
    answers each demo shows are drawn as `policies.train.validation_loss` draws them, from
    `answer_rate` and `answer_seed` (the run's `train.answer_rate` and `train.seed`). The model
    is put in eval mode for the attack and left as it was found.

    Args:
        performer: the performer attacked.
        demos: the expert demos it is scored on, teacher-forced.
        source: the demos' features.
        sets: site-set name -> the sites attacked together.
        radii: the attack's radii, fractions of the clean norm, all > 0.
        steps: PGD steps per radius.
        batch_size: demos per attacked batch.
        answer_rate: the chance each answer is shown, as in validation.
        answer_seed: the seed of the answers drawn.
    """
    if any(r <= 0 for r in radii) or not radii:
        raise ValueError(f"robust radii must be > 0 (the clean point is always measured): {radii}")
    unknown = sorted({s for sites in sets.values() for s in sites} - set(MAT_SITES))
    if unknown:
        raise ValueError(f"unknown attack sites {unknown}; valid: {', '.join(MAT_SITES)}")
    model = performer.model
    was = model.training
    model.eval()
    modules = model.sites()
    answers = choose_answers(demos, answer_rate, validation_generator(answer_seed))
    # Batches of demos of similar length: padding costs compute, and a demo's outcome does not
    # depend on its company (its ball, its mask and its attention are its own).
    order = sorted(range(len(demos)), key=lambda i: (len(demos[i].actions), i))
    out: dict[int, DemoRobustness] = {}
    try:
        for start in range(0, len(order), batch_size):
            rows = order[start : start + batch_size]
            found = _batch(performer, demos, source, rows, answers, sets, radii, steps, modules)
            out.update(zip(rows, found))
    finally:
        model.train(was)
    return [out[i] for i in range(len(demos))]


def _batch(performer, demos, source, rows, answers, sets, radii, steps, modules):
    inputs, actions, _ = make_batch(demos, source, rows, [answers[i] for i in rows], performer)
    inputs, labels = inputs.to(performer.device), actions.to(performer.device)
    model = performer.model
    masks = model.site_masks(inputs)

    def forward() -> torch.Tensor:
        return model(inputs)[0]  # the action logits (B, T, A); objects are not attacked

    counted = (labels != IGNORE).cpu()
    with torch.no_grad():
        clean = (forward().argmax(-1).cpu() == labels.cpu()) & counted
    robust: dict[str, list[torch.Tensor]] = {}
    done: dict[tuple[str, ...], list[torch.Tensor]] = {}
    for name, sites in sets.items():
        key = tuple(sites)
        if key not in done:
            result = mat.attack.robust_accuracy(
                forward,
                labels,
                {s: modules[s] for s in key},
                list(radii),
                steps=steps,
                norm="l2",
                radius="relative",
                masks={s: masks[s] for s in key},
                model=model,
            )
            done[key] = list(result.robust)
        robust[name] = done[key]
    return [
        DemoRobustness(
            key=demos[row].key,
            steps=int(counted[i].sum()),
            clean=int(clean[i].sum()),
            robust={name: [int(r[i].sum()) for r in per] for name, per in robust.items()},
        )
        for i, row in enumerate(rows)
    ]


def robustness(
    performer: Performer,
    demos: Sequence[Demo],
    source: FeatureSource,
    radii: Sequence[float],
    steps: int = 3,
    batch_size: int = 64,
    answer_rate: float = 0.5,
    answer_seed: int = 0,
) -> dict:
    """The JSON block an evaluation file keeps: the attack (its norm, radius kind, steps, radii
    and each site set of the performer's variant, `site_sets`) and every demo's outcome.

    Args:
        performer: the performer attacked; its variant's MAT sites give the site sets.
        demos: the expert demos it is scored on, teacher-forced.
        source: the demos' features.
        radii: the attack's radii, fractions of the clean norm, all > 0.
        steps: PGD steps per radius.
        batch_size: demos per attacked batch.
        answer_rate: the chance each answer is shown, as in validation.
        answer_seed: the seed of the answers drawn.
    """
    sets = site_sets(performer.spec.config.mat.sites)
    found = demo_robustness(
        performer, demos, source, sets, radii, steps, batch_size, answer_rate, answer_seed
    )
    attack = {
        "norm": "l2",
        "radius": "relative",
        "granularity": "sample",
        "steps": steps,
        "radii": [float(r) for r in radii],
        "sets": {name: list(sites) for name, sites in sets.items()},
    }
    return {"attack": attack, "demos": [d.to_dict() for d in found]}
