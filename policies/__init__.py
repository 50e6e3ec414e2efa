"""The reference policy: MAPer (the performer) and the Questioner, the variants (DialMAT, the
baseline, the paper's ablations), training with MAT, online episodes, and robust accuracy.

This package never sees a task: demonstrations come in as `Demo`s and environments are duck-typed
(see `policies.online`), so the built-in task, DialFRED or a user's own feed it alike.

>>> import policies
>>> policies.make_config("dialmat-mat-action").mat.sites
('act',)
>>> "baseline" in [v.name for v in policies.variant_infos()]
True
"""

from policies.config import MatConfig, PolicyConfig, QuestionerConfig, TrainConfig
from policies.data import Demo, Vocab, qa_statement
from policies.hookspecs import hookimpl
from policies.maper import MAPer
from policies.online import EpisodeRecord, run_episodes
from policies.policy import Performer, PolicySpec
from policies.questioner import AskAll, AskAppearance, LearnedQuestioner, NeverAsk, QuestionerNet
from policies.robust import DemoRobustness, demo_robustness, robustness, site_sets
from policies.train import train_performer
from policies.variants import make_config, variant_info, variant_infos

__all__ = [
    "AskAll",
    "AskAppearance",
    "Demo",
    "DemoRobustness",
    "EpisodeRecord",
    "LearnedQuestioner",
    "MAPer",
    "MatConfig",
    "NeverAsk",
    "Performer",
    "PolicyConfig",
    "PolicySpec",
    "QuestionerConfig",
    "QuestionerNet",
    "TrainConfig",
    "Vocab",
    "demo_robustness",
    "hookimpl",
    "make_config",
    "qa_statement",
    "robustness",
    "run_episodes",
    "site_sets",
    "train_performer",
    "variant_info",
    "variant_infos",
]
