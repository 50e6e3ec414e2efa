"""The built-in run presets: named tables of overrides over `RunConfig`'s defaults (the paper's).

A preset says which task data, encoders, sizes and training lengths every variant of a run
shares, and how many seeds and which variants an ablation runs by default (every built-in
variant unless it says). The built-ins are registered through
the `register_presets` hook (entry-point group `dialmat.presets`), the door a third party uses;
`benchmarks.config.PRESETS` is their registry.

>>> BUILTIN["quick"][0]["train"]["epochs"], BUILTIN["quick"][1]
(3, 3)
"""

from __future__ import annotations

from benchmarks.hookspecs import hookimpl
from policies.config import PAPER_ARCHS, TINY_ENCODERS
from policies.overrides import merge
from policies.variants import PAPER_VARIANTS

# The CPU scale the small presets share: tiny frozen encoders and a width-64 model, trained at
# a higher lr than E.T.'s width-768 one wants, and a small Questioner.
SMALL = {
    "policy": {
        **TINY_ENCODERS,
        "grid_attention": True,  # which cell holds the named object is what a pickup needs
        "d_model": 64,
        "heads": 4,
        "ff": 128,
        "input_dropout": 0.1,
        "words_dim": 64,
    },
    "train": {
        "epochs": 8,
        "batch_size": 32,
        "lr": 1e-3,
        "weight_decay": 0.01,
        "milestones": (0.75,),
    },
    "questioner": {"embed": 32, "hidden": 64, "pretrain_epochs": 6, "rl_episodes": 256},
}

BUILTIN = {  # name -> (overrides, seeds of an ablation, description[, variants of an ablation])
    "quick": (
        merge(
            SMALL,
            {
                "task": {"name": "dialgrid", "preset": "quick"},
                # Sized to fit 15 minutes on 2 cores: pooled answers, no attention dropout, 3
                # epochs on 2000 demos, a short Questioner. Why each, and how MAT's radius 0.3
                # was chosen on pseudo_valid: docs/notes/history.md.
                "policy": {
                    "answers": "pooled",
                    "attention_dropout": 0.0,
                    # K=2 (one MAT update a batch, what its table was measured with): K=3
                    # costs 1.5x a MAT run's training, which the 15 minutes do not have
                    "mat": {"eps": 0.3, "step_size": 0.3, "steps": 2},
                },
                "train": {"epochs": 3, "max_demos": 2000},
                "questioner": {"pretrain_epochs": 3, "rl_episodes": 32, "rl_batch": 16},
            },
        ),
        3,
        "the embedded default: tiny encoders, single-room BabyAI levels, CPU minutes",
        # The paper's Table 1 rows; MAT on text or image alone are two more variants that
        # `--variants` adds (7 x 3 runs do not fit the demo's 15 minutes on 2 cores).
        PAPER_VARIANTS,
    ),
    "standard": (
        merge(
            SMALL,
            {
                "task": {"name": "dialgrid", "preset": "standard"},
                "policy": {"d_model": 128, "heads": 4, "ff": 256},
                "train": {"epochs": 20},
                "questioner": {"rl_episodes": 1024},
            },
        ),
        5,
        "multi-room BabyAI levels, more data, a wider model: hours on CPU",
        PAPER_VARIANTS,
    ),
    "paper": (
        {
            "task": {"name": "dialgrid", "preset": "standard"},
            # The paper's encoders, from local weights only (nothing downloads at run time);
            # every other value is a default, and the defaults are the paper's (E.T.'s sizes).
            "policy": {
                "encoder_options": (
                    *PAPER_ARCHS,
                    ("clip-text", "pretrained", "openai"),
                    ("clip-image", "pretrained", "openai"),
                    ("deberta", "pretrained", True),
                    ("resnet", "pretrained", True),
                )
            },
        },
        3,
        "CLIP ViT-L/14, DeBERTa-v3-base, ResNet-50 from local weights, E.T. sizes; GPU",
        PAPER_VARIANTS,
    ),
    "tiny": (
        merge(
            SMALL,
            {
                "task": {"name": "dialgrid", "preset": "tiny"},
                "policy": {"d_model": 16, "heads": 2, "ff": 32, "layers": 1},
                "train": {"epochs": 2, "batch_size": 4, "checkpoint_every": 2},
                "questioner": {"pretrain_epochs": 2, "rl_episodes": 8, "rl_batch": 4},
                "eval": {"envs": 4},
            },
        ),
        2,
        "seconds: for tests and smoke runs",
    ),
}

# quick with a real pretrained text encoder on a machine with no hub access: all-MiniLM-L6-v2,
# with the `pretrained` extra's weights, plays the DeBERTa role; everything else is quick's.
MINILM = {
    "encoders": tuple(
        (role, "minilm" if role == "deberta" else name) for role, name in TINY_ENCODERS["encoders"]
    ),
    "encoder_options": (*TINY_ENCODERS["encoder_options"], ("deberta", "pretrained", True)),
}
BUILTIN["quick-pretrained"] = (
    merge(BUILTIN["quick"][0], {"policy": MINILM}),
    3,
    "quick with all-MiniLM-L6-v2's pretrained weights as the second text encoder",
    PAPER_VARIANTS,
)


# The decisive test of MAT (docs/guides/ablation.md): the shifted data with 2.1x the unseen
# episodes (pseudo_test 569), 600 training demos (a gap between fit and generalisation to
# regularise), all-MiniLM-L6-v2 in the DeBERTa role, 20 epochs with the checkpoint chosen on
# pseudo_valid loss, 10 seeds, and MAT with a radius relative to each site's output norm, which
# a model cannot escape by scaling its embeddings. Radius 0.003 and K=3 were chosen on
# pseudo_valid only (the sweep: docs/notes/history.md).
# Each method's own budget is in ARMS, below. The preset's default is the shared one:
# `budget=0.003` with a relative radius, which every built-in method maps onto its own
# parameters (mat's budget table), so that the mean norm of what each hook adds is 0.003 r per
# sample (r the clean output's norm; SMART's is per token, the same 0.003 r per sample in all);
# their other settings at their anchors' defaults. For MAT the map is eps = step_size = 0.003;
# its per-site configs say the same (quick's 0.3 would otherwise contradict the budget, which
# MatConfig refuses rather than let one of them win silently).
BUDGET = {
    "mat": {
        "options": {"budget": 0.003, "radius": "relative"},
        "eps": 0.003,
        "step_size": 0.003,
        "radius": "relative",
        "steps": 3,
    }
}
BUILTIN["decisive"] = (
    merge(
        BUILTIN["quick-pretrained"][0],
        {
            "task": {"preset": "quick-large-unseen"},
            "policy": BUDGET,
            "train": {"epochs": 20, "max_demos": 600},
        },
    ),
    10,
    "MAT's decisive test: shifted data, 600 demos, MiniLM, 10 seeds, 2 controls, 4 other "
    "methods; ~2.5 h on 2 cores",
    (
        "baseline",
        "dialmat-no-mat",
        "dialmat",
        "dialmat-random",
        "dialmat-fgm",
        "dialmat-mat-text",
        "dialmat-freelb",
        "dialmat-smart",
        "dialmat-r3f",
        "dialmat-neftune",
    ),
)


def _at(budget: float, mat: bool) -> dict:
    """One arm at its own budget (relative to r); MAT and its controls set eps and step_size to
    it as well, which their per-site configs must agree with."""
    sizes = {"eps": budget, "step_size": budget} if mat else {}
    return {"policy": {"mat": {"options": {"budget": budget}, **sizes}}}


# preset -> {variant: overrides over the preset's}. The decisive arms run each method at the
# budget its sweep chose on pseudo_valid (docs/results/budgets.md; the rule, docs/notes/budgets.md;
# tests/test_sweep.py applies it again to the committed points). Round two (0.0003 to 0.3 r, 3 for
# SMART) chose inside the grid for all but FGM, whose best is its floor, 0.0003 r.
ARMS: dict[str, dict] = {
    "decisive": {
        "dialmat": _at(0.003, mat=True),
        "dialmat-mat-text": _at(0.003, mat=True),  # MAT's budget
        "dialmat-random": _at(0.003, mat=True),
        "dialmat-fgm": _at(0.0003, mat=True),
        "dialmat-freelb": _at(0.001, mat=False),
        "dialmat-smart": _at(0.01, mat=False),
        "dialmat-r3f": _at(0.003, mat=False),
        "dialmat-neftune": _at(0.003, mat=False),
    }
}
# The decisive test compares every arm with w/o MAT and with the random control (the same norm
# along random directions: is it the adversarial direction that helps, or any noise?).
REFERENCES = {"decisive": ("dialmat-no-mat", "dialmat-random")}


@hookimpl
def register_presets(register):
    for name, (overrides, seeds, description, *variants) in BUILTIN.items():
        more = {"variants": variants[0]} if variants else {}
        if name in ARMS:
            more["arms"] = ARMS[name]
        if name in REFERENCES:
            more["references"] = REFERENCES[name]
        register(name, overrides, description=description, seeds=seeds, **more)
