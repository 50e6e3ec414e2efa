"""MAT: moment-based adversarial training for any embedding layer of any PyTorch model.

Depends on torch alone.

>>> import torch, mat
>>> emb = torch.nn.Embedding(100, 16)
>>> pert = mat.MomentPerturbation(emb, eps=1.0)
>>> trainer = mat.AdversarialTrainer({"tokens": pert}, steps=3, mode="ascent")
"""

from mat.batchnorm import frozen_batchnorm_stats
from mat.config import GRANULARITIES, PerturbationConfig
from mat.consistency import symmetric_kl
from mat.perturbation import MomentPerturbation
from mat.trainer import MODES, AdversarialTrainer, StepStats
from mat.update import moment_update_

__all__ = [
    "GRANULARITIES",
    "MODES",
    "AdversarialTrainer",
    "MomentPerturbation",
    "PerturbationConfig",
    "StepStats",
    "frozen_batchnorm_stats",
    "moment_update_",
    "symmetric_kl",
]
