"""AdversarialHFTrainer's construction checks every option before anything is attached, and a
step that is not finite never reaches the log: a tiny BERT from a config, the real Trainer."""

import math

import pytest
import torch
from test_integration_transformers import ContainsSeven, make_args, tiny_bert

from mat.integrations.transformers import AdversarialHFTrainer
from mat.trainer import LossNotFiniteError


def hooks(model) -> tuple[int, int]:
    """The input embeddings' forward hooks and pre-hooks."""
    embeddings = model.get_input_embeddings()
    return len(embeddings._forward_hooks), len(embeddings._forward_pre_hooks)


def same_state(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize(
    ("options", "error", "match"),
    [
        ({"options": {"budget": math.inf}}, ValueError, "budget must be .* finite"),
        ({"options": {"eps": math.nan}}, ValueError, "eps must be .* finite"),
        (
            {"options": [1, 2]},
            TypeError,
            r"options must be a mapping of the method's options .* got list \[1, 2\]",
        ),
        ({"trainer_options": [1, 2]}, TypeError, "trainer_options must be a mapping"),
        ({"trainer_options": {"steps": 0}}, ValueError, "steps >= 2"),
        ({"trainer_options": {"kl_weight": math.inf}}, ValueError, "kl_weight must be"),
        ({"trainer_options": {"clean_weight": math.nan}}, ValueError, "clean_weight must be"),
        ({"trainer_options": {"freeze_bn": "yes"}}, TypeError, "freeze_bn must be True"),
        ({"method": "smart", "trainer_options": {"steps": 3}}, ValueError, "not an opt"),
        ({"perturbation_seed": 1.5}, TypeError, "perturbation_seed must be an int"),
        ({"args_extra": {"neftune_noise_alpha": 5.0}}, ValueError, "method='neftune'"),
    ],
)
def test_a_failed_construction_leaves_the_model_as_it_was(options, error, match, tmp_path):
    options = dict(options)
    args = make_args(tmp_path, **options.pop("args_extra", {}))
    model = tiny_bert()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    assert hooks(model) == (0, 0)
    with pytest.raises(error, match=match):
        AdversarialHFTrainer(model=model, args=args, train_dataset=ContainsSeven(4), **options)
    assert hooks(model) == (0, 0)  # no hook left on the input embeddings
    assert same_state(model.state_dict(), before)
    # A corrected retry on the same model attaches one hook, not two.
    trainer = AdversarialHFTrainer(
        model=model, args=make_args(tmp_path), train_dataset=ContainsSeven(4)
    )
    assert hooks(model) == (1, 0) and trainer.perturbation.module is model.get_input_embeddings()


def test_a_bad_option_with_model_init_attaches_nothing_either(tmp_path):
    made = []

    def model_init():
        made.append(tiny_bert())
        return made[-1]

    with pytest.raises(ValueError, match="steps >= 2"):
        AdversarialHFTrainer(
            model_init=model_init,
            args=make_args(tmp_path),
            train_dataset=ContainsSeven(4),
            trainer_options={"steps": 1},
        )
    assert made and all(hooks(m) == (0, 0) for m in made)


def test_a_step_that_is_not_finite_is_never_logged_with_a_finite_loss(tmp_path):
    """SMART at a finite but enormous eps: the clean pass is finite, the final perturbed pass
    overflows to NaN. Today's log showed the clean loss while the weights became NaN; now the
    step stops with the error before its backward, and nothing is logged for it."""
    model = tiny_bert(dropout=0.0)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    args = make_args(tmp_path, max_steps=2, logging_strategy="steps", logging_steps=1)
    trainer = AdversarialHFTrainer(
        model=model,
        args=args,
        train_dataset=ContainsSeven(32),
        method="smart",
        options={"eps": 1e38},
    )
    with pytest.raises(LossNotFiniteError, match=r"perturbed at 'input_embeddings'"):
        trainer.train()
    logged = [entry for entry in trainer.state.log_history if "loss" in entry]
    assert all(not math.isfinite(entry["loss"]) for entry in logged)  # none finite; none at all
    assert same_state(model.state_dict(), before)  # no optimizer step was taken
