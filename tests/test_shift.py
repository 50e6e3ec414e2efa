"""The shift statistics: by hand on small inputs, and zero for a split against itself."""

import numpy as np
import pytest

from benchmarks.tasks import create_task
from benchmarks.tasks.shift import colour_histogram, histogram_distance, shift_stats, unseen_share


def test_unseen_share_counts_occurrences_of_words_train_never_had():
    train = ["Go to the ball.", "pick up the key"]
    other = ["go to the red ball", "grab the red key"]  # red, red, grab unseen: 3 of 9
    assert unseen_share(train, other) == pytest.approx(3 / 9)
    assert np.isnan(unseen_share(train, []))  # no tokens: not a measured 0


def test_colour_distance_by_hand():
    black = np.zeros((1, 2, 2, 3), np.uint8)
    half = np.concatenate([black, np.full((1, 2, 2, 3), 255, np.uint8)], axis=1)  # 4 of 8 white
    assert histogram_distance(colour_histogram([black]), colour_histogram([black])) == 0.0
    assert histogram_distance(colour_histogram([black]), colour_histogram([half])) == 0.5
    red = black.copy()
    red[..., 0] = 255  # another colour altogether: disjoint histograms
    assert histogram_distance(colour_histogram([black]), colour_histogram([red])) == 1.0


def test_colour_levels_split_at_multiples_of_32():
    # 8 levels per channel: 0..31 -> 0, 32..63 -> 1, ..., 224..255 -> 7; colour index r*64+g*8+b
    pixels = np.array([[[[31, 0, 0], [32, 0, 0], [0, 0, 255], [255, 255, 255]]]], np.uint8)
    hist = colour_histogram([pixels])
    assert [int(i) for i in np.flatnonzero(hist)] == [0, 7, 64, 511]
    assert np.allclose(hist[[0, 7, 64, 511]], 0.25)
    with pytest.raises(ValueError, match="uint8"):
        colour_histogram([pixels.astype(np.float32)])


def test_a_split_against_itself_has_no_shift(tiny_dataset):
    task = create_task("dialgrid")
    stats = shift_stats(task, tiny_dataset, ["train", "pseudo_test"])
    same = stats["train"]
    assert same["episodes"] > 0
    assert same["unseen_instruction_tokens"] == same["unseen_answer_tokens"] == 0.0
    assert same["colour_distance"] == 0.0
    assert 0.0 <= stats["pseudo_test"]["unseen_instruction_tokens"] <= 1.0
