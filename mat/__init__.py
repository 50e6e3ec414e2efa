"""Embedding-space adversarial training for any module of any PyTorch model.

MAT (the paper's moment-based method) and its siblings (FreeLB, PGD, FGM, SMART, R3F, NEFTune,
and a random-direction control) share one hook API (`Perturbation`), one `budget=`, schedules
as objects (`Schedule`) and one trainer; `mat.attack` measures the robustness they buy.
Depends on torch alone, and imports it on first use of a name: the exports are listed once, in
`mat/__init__.pyi` (see `mat.shared.lazy`), so `mat.shared` stays torch-free.

>>> import torch, mat
>>> emb = torch.nn.Embedding(100, 16)
>>> pert = mat.MomentPerturbation(emb, eps=1.0)
>>> trainer = mat.AdversarialTrainer({"tokens": pert}, steps=3, mode="ascent")
>>> other = mat.create_perturbation("freelb", torch.nn.Embedding(100, 16), budget=0.1)
>>> other.config.max_norm
0.1
"""

from mat.shared import lazy

__getattr__, __dir__, __all__ = lazy.exports(__name__, __file__)
