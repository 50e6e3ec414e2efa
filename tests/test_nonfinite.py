"""Non-finite input to mat: refused options, a NaN loss stopped before its backward, an empty
batch named, a site in eval mode warned about. Real modules and real steps throughout; the
gradients a refused step leaves are compared with those made before it by a plain backward."""

import math
import warnings

import pytest
import torch
import torch.nn.functional as F
from torch import nn

import mat
from mat.attack import pgd, robust_accuracy
from mat.trainer import LossNotFiniteError

INF, NAN = math.inf, math.nan


class Classifier(nn.Module):
    """Tokens (B, 3) -> logits (B, 2), through one embedding site."""

    def __init__(self, seed: int = 0):
        super().__init__()
        torch.manual_seed(seed)
        self.emb = nn.Embedding(10, 4)
        self.head = nn.Linear(12, 2)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        return self.head(self.emb(tokens).flatten(1))


TOKENS, LABELS = torch.tensor([[1, 2, 3], [4, 5, 6]]), torch.tensor([0, 1])

# (method, option, the config named in the error): every numeric option of every built-in.
OPTIONS = [
    *[("moment", o, "MAT") for o in ("eps", "step_size", "lr", "eps_div", "init_std")],
    ("moment", "budget", "MomentPerturbation"),
    ("random", "budget", "RandomDirection"),
    *[("freelb", o, "FreeLB") for o in ("adv_lr", "init_mag", "max_norm", "budget")],
    *[("pgd", o, "PGD") for o in ("eps", "step_size", "budget")],
    *[("fgm", o, "FGM") for o in ("eps", "budget")],
    *[("smart", o, "SMART") for o in ("noise_var", "step_size", "eps", "weight", "guard")],
    ("smart", "budget", "SMART"),
    *[("r3f", o, "R3F") for o in ("eps", "weight", "budget")],
    *[("neftune", o, "NEFTune") for o in ("alpha", "budget")],
]


@pytest.mark.parametrize("value", [INF, -INF, NAN])
@pytest.mark.parametrize(("method", "option", "config"), OPTIONS)
def test_a_non_finite_option_is_refused_naming_it_the_method_and_what_is_valid(
    method, option, config, value
):
    module = nn.Embedding(10, 4)
    sign = ">=" if option in ("init_std", "init_mag", "max_norm") else ">"
    with pytest.raises(ValueError, match=rf"{config} config: {option} must be a number {sign} "):
        mat.create_perturbation(method, module, **{option: value})
    # and the message says what is valid: a finite number
    with pytest.raises(ValueError, match=r"and finite, got (inf|-inf|nan)$"):
        mat.create_perturbation(method, module, **{option: value})
    assert not module._forward_hooks  # refused before the hook went on


@pytest.mark.parametrize(("option", "value"), [("clean_weight", INF), ("kl_weight", INF)])
def test_the_trainers_weights_must_be_finite(option, value):
    pert = mat.MomentPerturbation(nn.Embedding(10, 4))
    with pytest.raises(ValueError, match=rf"AdversarialTrainer config: {option} must be .* finite"):
        mat.AdversarialTrainer(pert, **{option: value})
    with pytest.raises(TypeError, match="freeze_bn must be True, False or None"):
        mat.AdversarialTrainer(pert, freeze_bn="yes")


# -- the attack ---------------------------------------------------------------------------------


class Counting(nn.Module):
    """An eval-mode embedding whose forwards are counted: a refusal up front runs none."""

    def __init__(self):
        super().__init__()
        self.emb = nn.Embedding(4, 2).eval()
        with torch.no_grad():
            self.emb.weight.copy_(torch.eye(4, 2))
        self.calls = 0

    def forward(self) -> torch.Tensor:
        self.calls += 1
        return self.emb(torch.arange(4))


@pytest.mark.parametrize(
    ("call", "named"),
    [
        (lambda m, y: pgd(m, y, {"emb": m.emb}, eps=INF), "eps"),
        (lambda m, y: pgd(m, y, {"emb": m.emb}, eps=NAN), "eps"),
        (lambda m, y: pgd(m, y, {"emb": m.emb}, eps=0.1, step_size=INF), "step_size"),
        (lambda m, y: robust_accuracy(m, y, {"emb": m.emb}, [0.0, INF]), "each radius"),
        (lambda m, y: robust_accuracy(m, y, {"emb": m.emb}, [0, 0.1], step_size=INF), "step_size"),
    ],
)
def test_the_attack_refuses_non_finite_sizes_up_front_naming_the_argument(call, named):
    model = Counting()
    with pytest.raises(ValueError, match=rf"{named} must be a number .* and finite, got (inf|nan)"):
        call(model, torch.tensor([0, 1, 0, 1]))
    assert model.calls == 0  # nothing ran: the logits are not blamed


def test_a_classifiers_robust_accuracy_refuses_an_infinite_radius():
    from mat.integrations.hf_robust import classifier_robust_accuracy

    with pytest.raises(ValueError, match=r"radii must be .* numbers >= 0 and finite"):
        classifier_robust_accuracy(nn.Linear(2, 2), [], [0.0, INF])


def test_the_attack_names_an_empty_batch_and_its_shape():
    emb = nn.Embedding(4, 2).eval()
    empty = torch.zeros(0, dtype=torch.long)
    with pytest.raises(ValueError, match=r"the batch is empty \(labels of shape \(0,\), logits "):
        pgd(lambda: emb(empty), empty, {"emb": emb}, eps=0.1)
    ignored = torch.full((4,), -100)  # not empty: every label ignored is still said as such
    with pytest.raises(ValueError, match="every label is -100"):
        pgd(lambda: emb(torch.arange(4)), ignored, {"emb": emb}, eps=0.1)


# -- a loss that is not finite ------------------------------------------------------------------

CONFIGS = {"freelb": {"init_mag": 0.1}}  # a random start: its pass 0 is perturbed


def passes_of(method: str) -> int:
    model = Classifier()
    pert = mat.create_perturbation(method, model.emb, seed=1, site="emb", **CONFIGS.get(method, {}))
    trainer = mat.AdversarialTrainer(pert)
    stats = trainer.step(poisoned(model, trainer, at=0))
    pert.remove()
    return stats.passes


def poisoned(model: Classifier, trainer: mat.AdversarialTrainer, at: int, logits_only=False):
    """The closure, whose forward number `at` (1 the first; 0 none) returns a NaN loss, keeping
    its graph, as a diverged model or a broken batch would; or (`logits_only`) NaN logits
    beside a finite loss."""
    calls = []

    def closure():
        calls.append(1)
        logits = model(TOKENS)
        loss = F.cross_entropy(logits, LABELS)
        if len(calls) == at:
            if logits_only:
                logits = logits * NAN
            else:
                loss = loss * NAN
        return (loss, logits) if trainer.needs_logits else loss

    return closure


def existing_gradients(model: Classifier) -> dict[str, torch.Tensor]:
    """The caller's accumulated gradients before the step: a plain backward of another batch."""
    F.cross_entropy(model(TOKENS.flip(0)), LABELS).backward()
    return {n: p.grad.clone() for n, p in model.named_parameters()}


BUILTINS = [n for n in mat.list_perturbations() if mat.get_method(n).source == "mat"]
CASES = [(m, at) for m in BUILTINS for at in range(1, passes_of(m) + 1)]


@pytest.mark.parametrize(("method", "at"), CASES)
def test_a_nan_loss_in_any_pass_raises_before_its_backward(method, at):
    model = Classifier()
    pert = mat.create_perturbation(method, model.emb, seed=1, site="emb", **CONFIGS.get(method, {}))
    trainer = mat.AdversarialTrainer(pert)
    before = existing_gradients(model)
    with pytest.raises(LossNotFiniteError, match=rf"a loss of nan in forward {at} of the step"):
        trainer.step(poisoned(model, trainer, at))
    for name, p in model.named_parameters():
        assert torch.isfinite(p.grad).all(), name  # no NaN reached a gradient
        if at == 1:  # nothing was backpropagated yet: the caller's gradients, exactly
            assert torch.equal(p.grad, before[name]), name
    assert not pert._armed  # and the site is disarmed, as after any error in a step


def test_the_error_says_which_pass_and_what_to_change():
    model = Classifier()
    trainer = mat.AdversarialTrainer({"emb": mat.MomentPerturbation(model.emb)}, steps=3)
    with pytest.raises(LossNotFiniteError, match=r"\(the clean pass, nothing perturbed\)"):
        trainer.step(poisoned(model, trainer, at=1))
    with pytest.raises(LossNotFiniteError, match=r"\(perturbed at 'emb'\).*lower the budget"):
        trainer.step(poisoned(model, trainer, at=2))
    # a ValueError too, so that a command line says it in one line as a user's error
    assert issubclass(LossNotFiniteError, ValueError)


def test_an_infinite_loss_is_refused_as_a_nan_one_is():
    model = Classifier()
    trainer = mat.AdversarialTrainer({"emb": mat.MomentPerturbation(model.emb)}, steps=2)
    with pytest.raises(LossNotFiniteError, match="a loss of inf in forward 1"):
        trainer.step(lambda: F.cross_entropy(model(TOKENS), LABELS) * INF)
    assert all(p.grad is None for p in model.parameters())


@pytest.mark.parametrize(("method", "at"), [("moment", 2), ("smart", 3), ("r3f", 2)])
def test_nan_logits_in_a_kl_term_raise_before_the_backward(method, at):
    """The loss is finite, the KL term the schedule adds is not (SMART's and R3F's final term,
    an ascent's kl_weight)."""
    model = Classifier()
    pert = mat.create_perturbation(method, model.emb, site="emb")
    trainer = mat.AdversarialTrainer(pert, kl_weight=1.0 if method == "moment" else None)
    with pytest.raises(LossNotFiniteError, match=rf"objective .* is nan in forward {at}"):
        trainer.step(poisoned(model, trainer, at, logits_only=True))
    assert all(p.grad is None or torch.isfinite(p.grad).all() for p in model.parameters())


# -- a site in eval mode ------------------------------------------------------------------------


def test_a_site_in_eval_mode_is_warned_about_once_per_trainer():
    model = Classifier().eval()
    trainer = mat.AdversarialTrainer({"emb": mat.MomentPerturbation(model.emb)}, steps=3)
    closure = poisoned(model, trainer, at=0)
    with pytest.warns(UserWarning, match=r"site\(s\) 'emb' in eval mode.*call model.train\(\)"):
        stats = trainer.step(closure)
    assert stats.losses[0] == stats.losses[1] == stats.losses[2]  # three clean passes indeed
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        trainer.step(closure)  # once per trainer
        model.train()
        trainer.step(closure)  # and never in training mode
    model.eval()
    again = mat.AdversarialTrainer(trainer.sites, steps=3)
    with pytest.warns(UserWarning, match="in eval mode"):
        again.step(closure)
