"""The wording task: its generated examples, their splits and shift, the cache and the CLI."""

import json
import re
from collections import Counter

import pytest

from benchmarks.cli import main
from benchmarks.tasks import TaskUnsupportedError, create_task
from benchmarks.tasks.dialgrid.language import mentions
from benchmarks.tasks.wording import (
    HELDOUT_SPLITS,
    LABELS,
    SPLITS,
    WordingDataError,
    format_shift,
    load_examples,
    shift_stats,
)
from benchmarks.tasks.wording.generate import DatasetMismatchError

# Words of seen forms only (written out by hand from the seen colours, nouns, verbs, clause
# orders and wrappers): a held-out sentence has none of them.
SEEN_ONLY = set(
    "red green blue purple yellow grey gray ball toy box crate key metal "
    "walk head pick up grab past avoid ignore please now ok then".split()
)


def words(text):
    return re.findall(r"[a-z]+", text.lower())


def generate(out, preset="tiny", **kwargs):
    return create_task("wording").generate(preset, out, progress=False, **kwargs)


@pytest.fixture(scope="module")
def standard(tmp_path_factory):
    root = tmp_path_factory.mktemp("wording") / "standard"
    generate(root, "standard")
    return root, {split: load_examples(root, split) for split in SPLITS}


def test_same_seed_same_bytes_and_another_seed_other_sentences(tmp_path):
    generate(tmp_path / "a")
    generate(tmp_path / "b")
    generate(tmp_path / "c", seed=1)
    names = sorted(p.name for p in (tmp_path / "a").iterdir() if p.name[0] != ".")
    assert names == sorted(["dataset.json", *(f"{s}.jsonl" for s in SPLITS)])
    for name in names:
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes(), name
    assert (tmp_path / "a" / "train.jsonl").read_bytes() != (
        tmp_path / "c" / "train.jsonl"
    ).read_bytes()


def test_the_standard_sizes_and_balanced_labels(standard):
    root, data = standard
    sizes = {"train": 2000, "valid": 300, "test": 400, "heldout_valid": 400, "heldout_test": 400}
    assert {s: len(rows) for s, rows in data.items()} == sizes
    manifest = json.loads((root / "dataset.json").read_text())
    assert manifest["task"] == "wording" and manifest["complete"]
    assert manifest["labels"] == list(LABELS) and len(LABELS) == 18
    for split, rows in data.items():
        counts = Counter(e.label for e in rows)
        assert set(counts) == set(range(18)), split
        assert max(counts.values()) - min(counts.values()) <= 1, split  # 2000 / 18: 111 or 112
        assert manifest["splits"][split]["examples"] == sizes[split]
        assert manifest["splits"][split]["with_distractor"] == round(0.8 * sizes[split])
        assert len({e.key for e in rows}) == len(rows)


def test_the_label_is_the_target_named_and_its_clause_is_first_or_second(standard):
    """Read with dialgrid's own parser of every seen and held-out word: each sentence names its
    label's object; one with a distractor names another object too, and the target comes first
    in some sentences of every split and second in others."""
    _, data = standard
    for split, rows in data.items():
        first = two = 0
        for e in rows:
            named = [f"{c} {t}" for c, t in mentions(e.text)]
            assert LABELS[e.label] in named, (split, e.text)
            if len(named) == 2:
                assert named[0] != named[1], e.text
                two += 1
                first += named[0] == LABELS[e.label]
        assert two == round(0.8 * len(rows)), split
        assert 0.3 < first / two < 0.7, (split, first / two)


def test_held_out_splits_use_only_held_out_words_and_share_none(standard):
    _, data = standard
    train_words = {w for e in data["train"] for w in words(e.text)}
    assert SEEN_ONLY <= train_words  # the list above is right: training does show them
    unseen = {}
    for split in HELDOUT_SPLITS:
        unseen[split] = set()
        for e in data[split]:
            ws = words(e.text)
            assert not SEEN_ONLY & set(ws), (split, e.text)
            new = [w for w in ws if w not in train_words]
            assert len(new) >= 3, (split, e.text)  # verb, colour and noun at least
            unseen[split] |= set(new)
    assert unseen["heldout_valid"] and unseen["heldout_test"]
    assert not unseen["heldout_valid"] & unseen["heldout_test"]
    assert {"crimson", "sphere"} <= unseen["heldout_valid"]
    assert {"scarlet", "orb"} <= unseen["heldout_test"]


def test_no_sentence_is_in_two_splits(standard):
    _, data = standard
    texts = [e.text for rows in data.values() for e in rows]
    assert len(set(texts)) == len(texts)


def test_shift_stats_on_a_handmade_example():
    train = ["grab the red ball", "avoid the box"]
    other = ["grab the crimson ball", "avoid the box", "take it"]
    stats = shift_stats({"train": train, "heldout_test": other}, tokenize=lambda t: t.split()[:1])
    s = stats["heldout_test"]
    assert list(stats) == ["heldout_test"] and s["examples"] == 3
    assert s["unseen_word_tokens"] == pytest.approx(3 / 9)  # crimson; take, it
    assert s["sentences_with_unseen_word"] == pytest.approx(2 / 3)
    assert s["new_sentences"] == pytest.approx(2 / 3)  # "avoid the box" is train's
    assert s["unseen_subword_tokens"] == pytest.approx(1 / 3)  # first words: take
    assert s["sentences_with_unseen_subword"] == pytest.approx(1 / 3)
    text = format_shift(stats)
    assert "heldout_test" in text and "0.333" in text and "unseen subwords" in text
    with pytest.raises(ValueError, match="needs a 'train' split"):
        shift_stats({"test": other})


def test_shift_of_the_standard_data(standard):
    root, data = standard
    stats = shift_stats(root)
    assert list(stats) == ["valid", "test", "heldout_valid", "heldout_test"]
    assert json.loads((root / "dataset.json").read_text())["shift"] == stats
    assert stats["test"]["unseen_word_tokens"] == 0 and stats["valid"]["unseen_word_tokens"] == 0
    known = {w for e in data["train"] for w in words(e.text)}
    for split in HELDOUT_SPLITS:
        tokens = [w for e in data[split] for w in words(e.text)]
        expected = sum(w not in known for w in tokens) / len(tokens)
        assert stats[split]["unseen_word_tokens"] == pytest.approx(expected) and expected > 0.3
        assert stats[split]["sentences_with_unseen_word"] == 1.0
        assert stats[split]["new_sentences"] == 1.0
    by_example = shift_stats(data, tokenize=str.split)
    assert by_example["test"]["unseen_subword_tokens"] == 0
    assert by_example["heldout_test"]["unseen_subword_tokens"] > 0.3


def test_a_finished_dataset_is_not_rewritten(tmp_path):
    first = generate(tmp_path)
    stamps = {p.name: p.stat().st_mtime_ns for p in tmp_path.iterdir()}
    assert generate(tmp_path) == first
    assert generate(tmp_path, verify=True) == first
    assert {p.name: p.stat().st_mtime_ns for p in tmp_path.iterdir()} == stamps


def test_another_config_is_refused_unless_overwritten(tmp_path):
    generate(tmp_path)
    with pytest.raises(DatasetMismatchError, match=rf"{tmp_path}.*seed: 0 there, 1 asked"):
        generate(tmp_path, seed=1)
    with pytest.raises(DatasetMismatchError, match="train: 64 there, 2000 asked"):
        generate(tmp_path, "standard")
    assert generate(tmp_path, seed=1, overwrite=True)["config"]["seed"] == 1
    assert json.loads((tmp_path / "dataset.json").read_text())["config"]["seed"] == 1
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("not a dataset")
    with pytest.raises(DatasetMismatchError, match="not empty"):
        generate(tmp_path / "other")


@pytest.mark.parametrize("damage", ["corrupt", "truncate", "delete"])
def test_a_damaged_file_is_named_and_regenerated_with_verify(tmp_path, damage):
    generate(tmp_path, train=40)
    path = tmp_path / "train.jsonl"
    good = path.read_bytes()
    if damage == "corrupt":
        path.write_bytes(good.replace(b"the", b"teh", 1))
    elif damage == "truncate":
        path.write_bytes(good[:-10])
    else:
        path.unlink()
    with pytest.raises(WordingDataError, match=r"train\.jsonl.*--preset tiny.*--set train=40"):
        load_examples(tmp_path, "train")
    assert "repaired" not in generate(tmp_path, train=40)  # no verify: not looked at
    repaired = generate(tmp_path, train=40, verify=True)["repaired"]
    assert list(repaired) == ["train.jsonl"]
    assert path.read_bytes() == good
    assert len(load_examples(tmp_path, "train")) == 40


def test_missing_splits_and_folders_are_named(tmp_path):
    with pytest.raises(WordingDataError, match=f"{tmp_path / 'none'}: no such dataset folder"):
        load_examples(tmp_path / "none", "train")
    with pytest.raises(WordingDataError, match="no dataset.json"):
        load_examples(tmp_path, "train")
    generate(tmp_path)
    valid = "valid: train, valid, test, heldout_valid, heldout_test"
    with pytest.raises(WordingDataError, match=f"unknown split 'valid_unseen' of wording; {valid}"):
        load_examples(tmp_path, "valid_unseen")
    (tmp_path / "heldout_test.jsonl").unlink()
    with pytest.raises(WordingDataError, match=r"heldout_test\.jsonl: missing; regenerate it"):
        load_examples(tmp_path, "heldout_test")


def test_the_task_has_examples_not_trajectories(tmp_path):
    task = create_task("wording")
    with pytest.raises(TaskUnsupportedError, match="examples, not trajectories"):
        task.load(tmp_path, "train")
    with pytest.raises(TaskUnsupportedError, match="no online environment"):
        task.make_env()
    generate(tmp_path)
    assert task.examples(tmp_path, "valid") == load_examples(tmp_path, "valid")


def test_the_cli_lists_and_generates_it(tmp_path, capsys):
    assert main(["tasks"]) == 0
    (line,) = [row for row in capsys.readouterr().out.splitlines() if row.startswith("wording")]
    assert "standard, tiny" in line and "benchmarks.tasks.wording" in line
    out = tmp_path / "w"
    args = ["data", "--task", "wording", "--preset", "tiny", "--out", str(out), "--no-progress"]
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "heldout_test     32 examples, 26 with a distractor" in printed  # round(0.8 * 32)
    assert "unseen words" in printed and f"wrote {out}" in printed
    assert len(load_examples(out, "heldout_valid")) == 32
    (out / "test.jsonl").write_text("damaged\n")
    assert main(args) == 0
    assert "repaired test.jsonl" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="seed: 0 there, 1 asked"):
        main([*args, "--set", "seed=1"])
    with pytest.raises(SystemExit, match="'wording.colour'. Valid keys there"):
        main([*args, "--set", "colour=1"])
    with pytest.raises(SystemExit, match="no preset 'quick'; valid: standard, tiny"):
        main(["data", "--task", "wording", "--preset", "quick", "--out", str(out)])
