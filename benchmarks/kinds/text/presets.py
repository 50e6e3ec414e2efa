"""The text kind's presets: tables of overrides over `TextRunConfig`'s defaults.

- `text`: all-MiniLM-L6-v2's pretrained weights fine-tuned on the wording data's 2000
  training sentences, every arm at the budget its sweep chose, 10 seeds, evaluated on
  heldout_test.
- `text-sweep`: the same runs on heldout_valid, with fewer seeds, for choosing budgets.
- `text-tiny`: a 2-layer model of width 32 from a config (no weights) on the tiny data, for
  tests and smoke runs: seconds.

>>> from benchmarks.config import preset_info
>>> preset_info("text").kind, preset_info("text").seeds
('text', 10)
"""

from __future__ import annotations

from benchmarks.hookspecs import hookimpl
from benchmarks.kinds.text.config import ARMS

REFERENCES = ("plain", "random")  # every arm against plain fine-tuning and the random control
# arm -> its budget in the decisive run, as the sweep chose it on heldout_valid, seeds 0 to 2
# (docs/results/text-budgets.md, the rule in docs/notes/text-budgets.md; tests/test_sweep.py
# applies the rule again to the committed points). r3f and random are best at the floor,
# 0.0003 r: no budget of theirs beat their smallest.
CHOSEN: dict[str, dict] = {
    arm: {"method": {"budget": budget}}
    for arm, budget in {
        "moment": 0.03,
        "random": 0.0003,
        "freelb": 0.03,
        "pgd": 0.1,
        "fgm": 0.003,
        "smart": 0.1,
        "r3f": 0.0003,
        "neftune": 0.03,
    }.items()
}

BUILTIN = {  # name -> (overrides, seeds, description)
    "text": (
        {"task": {"name": "wording", "preset": "standard"}},
        10,
        "all-MiniLM-L6-v2 fine-tuned through the Hugging Face Trainer, 9 arms; ~3 h on 2 cores",
    ),
    "text-sweep": (
        {
            "task": {"name": "wording", "preset": "standard"},
            # the frontier's radius alone, and seen accuracy on valid: the sweep reads neither
            # test split
            "eval": {"robust_radii": (0.01,), "seen_split": "valid"},
        },
        3,
        "the text preset's runs for a budget sweep on heldout_valid (--split heldout_valid)",
    ),
    "text-tiny": (
        {
            "task": {"name": "wording", "preset": "tiny"},
            "model": {
                "pretrained": False,
                "hidden_size": 32,
                "layers": 2,
                "heads": 2,
                "intermediate_size": 64,
                "max_length": 32,
            },
            "train": {"epochs": 2, "batch_size": 8, "lr": 1e-3, "save_steps": 4},
            "method": {"budget": 0.05},
            "eval": {"robust_radii": (0.1, 0.3), "attack_steps": 2, "batch_size": 16},
        },
        2,
        "seconds: a random 2-layer model from a config on the tiny wording data, for tests",
    ),
}


@hookimpl
def register_presets(register):
    for name, (overrides, seeds, description) in BUILTIN.items():
        register(
            name,
            overrides,
            description=description,
            seeds=seeds,
            variants=tuple(ARMS),
            references=REFERENCES,
            kind="text",
            **({"arms": CHOSEN} if name == "text" else {}),
        )
