"""SR, PWSR and ALFRED's length-weighted SR against cases worked by hand."""

import pytest

from benchmarks.stats.metrics import EpisodeOutcome, summarize


def test_hand_computed_case():
    # success in 5 steps vs expert 5 -> weight 1; success in 8 vs expert 4 -> 0.5;
    # success in 2 vs expert 3 -> capped at 1; failure -> 0
    outcomes = [
        EpisodeOutcome("a:0", True, steps=5, expert_steps=5, fails=0, questions=1),
        EpisodeOutcome(
            "a:1", True, steps=8, expert_steps=4, fails=2, questions=2, invalid_questions=1
        ),
        EpisodeOutcome("b:0", True, steps=2, expert_steps=3, fails=0),
        EpisodeOutcome(
            "c:0", False, steps=10, expert_steps=8, fails=10, questions=1, invalid_questions=1
        ),
    ]
    m = summarize(outcomes)
    assert m["episodes"] == 4
    assert m["sr"] == pytest.approx(3 / 4)
    assert m["pwsr"] == pytest.approx((1 + 0.5 + 1 + 0) / 4)
    # ALFRED: sum(s_spl * L*) / sum(L*) = (5 + 0.5*4 + 3 + 0) / (5 + 4 + 3 + 8)
    assert m["plw_sr"] == pytest.approx(10 / 20)
    assert m["questions_per_episode"] == pytest.approx(4 / 4)
    assert m["invalid_question_rate"] == pytest.approx(2 / 4)
    assert m["mean_fails"] == pytest.approx(12 / 4)


def test_no_questions_and_empty_input():
    m = summarize([EpisodeOutcome("a:0", False, 3, 3)])
    assert m["sr"] == m["pwsr"] == m["plw_sr"] == m["invalid_question_rate"] == 0.0
    with pytest.raises(ValueError, match="no episode outcomes"):
        summarize([])
