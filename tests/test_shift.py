"""The shift statistics: by hand on small inputs, and zero for a split against itself."""

import numpy as np
import pytest

from benchmarks.tasks import create_task
from benchmarks.tasks.shift import colour_histogram, histogram_distance, shift_stats, unseen_share


def test_unseen_share_counts_occurrences_of_words_train_never_had():
    train = ["Go to the ball.", "pick up the key"]
    other = ["go to the red ball", "grab the red key"]  # red, red, grab unseen: 3 of 9
    assert unseen_share(train, other) == pytest.approx(3 / 9)
    assert unseen_share(train, []) == 0.0


def test_colour_distance_by_hand():
    black = np.zeros((1, 2, 2, 3), np.uint8)
    half = np.concatenate([black, np.full((1, 2, 2, 3), 255, np.uint8)], axis=1)  # 4 of 8 white
    assert histogram_distance(colour_histogram([black]), colour_histogram([black])) == 0.0
    assert histogram_distance(colour_histogram([black]), colour_histogram([half])) == 0.5
    red = black.copy()
    red[..., 0] = 255  # one channel of three moves all its mass
    assert histogram_distance(colour_histogram([black]), colour_histogram([red])) == (
        pytest.approx(1 / 3)
    )


def test_a_split_against_itself_has_no_shift(tiny_dataset):
    stats = shift_stats(create_task("dialgrid"), tiny_dataset, ["train", "pseudo_test"])
    same = stats["train"]
    assert same["episodes"] > 0
    assert same["unseen_instruction_tokens"] == same["unseen_answer_tokens"] == 0.0
    assert same["colour_distance"] == 0.0
    assert 0.0 <= stats["pseudo_test"]["colour_distance"] <= 1.0
