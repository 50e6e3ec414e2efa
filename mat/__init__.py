"""Embedding-space adversarial training for any module of any PyTorch model.

MAT (the paper's moment-based method) and its siblings (FreeLB, PGD, FGM, SMART, R3F, NEFTune,
and a random-direction control) share one hook API (`Perturbation`), one `budget=`, schedules
as objects (`Schedule`) and one trainer; `mat.attack` measures the robustness they buy.
Depends on torch alone.

>>> import torch, mat
>>> emb = torch.nn.Embedding(100, 16)
>>> pert = mat.MomentPerturbation(emb, eps=1.0)
>>> trainer = mat.AdversarialTrainer({"tokens": pert}, steps=3, mode="ascent")
>>> other = mat.create_perturbation("freelb", torch.nn.Embedding(100, 16), budget=0.1)
>>> other.config.max_norm
0.1
"""

from mat import attack
from mat.batchnorm import frozen_batchnorm_stats
from mat.config import GRANULARITIES, MomentConfig
from mat.consistency import symmetric_kl
from mat.freelb import FreeLB, FreeLBConfig
from mat.moment import MomentPerturbation
from mat.neftune import NEFTune, NEFTuneConfig
from mat.perturbation import Perturbation
from mat.pgd import FGM, PGD, FGMConfig, PGDConfig
from mat.r3f import R3F, R3FConfig
from mat.registry import (
    create_perturbation,
    get_method,
    list_perturbations,
    register_perturbation,
    unregister_perturbation,
)
from mat.schedule import (
    ASCENT,
    FREE,
    NOISE,
    R3F_SCHEDULE,
    SMART_SCHEDULE,
    Ascent,
    Passes,
    Regularised,
    Schedule,
)
from mat.smart import SMART, SMARTConfig
from mat.trainer import MODES, AdversarialTrainer, LossNotFiniteError, StepStats
from mat.update import moment_update_

__all__ = [
    "ASCENT",
    "FREE",
    "FGM",
    "GRANULARITIES",
    "MODES",
    "NOISE",
    "PGD",
    "R3F",
    "R3F_SCHEDULE",
    "SMART",
    "SMART_SCHEDULE",
    "AdversarialTrainer",
    "Ascent",
    "FGMConfig",
    "FreeLB",
    "FreeLBConfig",
    "LossNotFiniteError",
    "MomentPerturbation",
    "NEFTune",
    "NEFTuneConfig",
    "PGDConfig",
    "Passes",
    "Perturbation",
    "MomentConfig",
    "R3FConfig",
    "Regularised",
    "SMARTConfig",
    "Schedule",
    "StepStats",
    "attack",
    "create_perturbation",
    "frozen_batchnorm_stats",
    "get_method",
    "list_perturbations",
    "moment_update_",
    "register_perturbation",
    "symmetric_kl",
    "unregister_perturbation",
]
