"""dialgrid's language and look shift: held-out forms only where they belong, and the online
oracle speaking as the recorded one did."""

import hashlib
import json
import re
from importlib import metadata

import numpy as np
import pytest
from test_oracle import _bin_from_tangents, _second_route  # the same second route

from benchmarks.tasks.dataset import load_split
from benchmarks.tasks.dialgrid import language, world
from benchmarks.tasks.dialgrid.config import UNSEEN_HELD_OUT, DialGridConfig, SplitSpec, preset
from benchmarks.tasks.dialgrid.language import Draw, Forms, Speaker
from benchmarks.tasks.dialgrid.look import FLOORS, GAINS, Look
from benchmarks.tasks.dialgrid.oracle import BINS
from benchmarks.tasks.shift import shift_stats

SEEN_SPLITS = ("train", "valid_seen")


def _forms(value) -> list[str]:
    """Every string inside a form (a template, or a tuple of bearing or turn words)."""
    return [value] if isinstance(value, str) else [w for v in value for w in _forms(v)]


def _words(parts) -> set[str]:
    return {w for form in parts for text in _forms(form) for w in re.findall(r"[a-z]+", text)}


def _families() -> list[Forms]:
    tables = (language.VERBS, language.NOUNS, language.COLOURS, language.LOCATIONS)
    wrappers = [language.POLITE, language.FILLER, language.CONNECTIVES]
    return [f for t in tables for f in t.values()] + wrappers + list(language.ANSWERS.values())


# Words that only a held-out form has (computed from the tables, not from the recorded draws)
SEEN_WORDS = _words(form for f in _families() for form in f.seen) | {"step", "steps", "in", "room"}
HELD_OUT_WORDS = _words(form for f in _families() for form in f.held_out) - SEEN_WORDS


def _texts(root, split):
    episodes = load_split(root, split).episodes()
    return [e.subgoal.instruction for e in episodes] + [
        a.text for e in episodes for a in e.subgoal.answers
    ]


def test_held_out_words_are_only_in_the_unseen_split(tiny_dataset):
    assert {"crimson", "orb", "approach", "kindly"} <= HELD_OUT_WORDS
    for split in SEEN_SPLITS:
        found = {w for t in _texts(tiny_dataset, split) for w in re.findall("[a-z]+", t.lower())}
        assert not found & HELD_OUT_WORDS, split
    unseen = " ".join(_texts(tiny_dataset, "valid_unseen")).lower()
    assert len(set(re.findall("[a-z]+", unseen)) & HELD_OUT_WORDS) >= 10


def test_recorded_draws_and_looks_follow_the_split(tiny_dataset):
    seen_looks = {(f, g) for f in FLOORS.seen for g in GAINS.seen}
    for split in (*SEEN_SPLITS, "valid_unseen"):
        held = drawn = 0
        for traj in load_split(tiny_dataset, split).trajectories:
            scene = traj.scene
            groups = [scene["speaker_forms"], *scene["instruction_forms"], scene["look_forms"]]
            held += sum(len(g["held_out"]) for g in groups)
            drawn += sum(g["drawn"] for g in groups)
            look = Look.from_dict(scene["look"])
            if split in SEEN_SPLITS:
                assert (look.floor, look.gain) in seen_looks
        if split in SEEN_SPLITS:
            assert held == 0 and drawn > 0
        else:  # each draw is held out with chance UNSEEN_HELD_OUT: within 0.15 over 100+ draws
            assert drawn > 100 and abs(held / drawn - UNSEEN_HELD_OUT) < 0.15


def test_shift_stats_count_the_held_out_forms(tiny_dataset):
    stats = shift_stats(_task(), tiny_dataset, ["valid_seen", "valid_unseen"])
    assert stats["valid_seen"]["held_out_forms"] == 0.0
    assert stats["valid_seen"]["held_out_looks"] == 0.0
    assert abs(stats["valid_unseen"]["held_out_forms"] - UNSEEN_HELD_OUT) < 0.15
    assert stats["valid_unseen"]["unseen_instruction_tokens"] > 0.05
    assert stats["valid_unseen"]["colour_distance"] > stats["valid_seen"]["colour_distance"]


def _task():
    from benchmarks.tasks import create_task

    return create_task("dialgrid")


def test_the_online_oracle_says_what_was_recorded(tiny_dataset, dialgrid_env):
    """At a subgoal's start the live answers are the stored ones, word for word: the online
    oracle speaks in the trajectory's own phrasing."""
    compared = 0
    for split in ("train", "valid_unseen"):
        for episode in load_split(tiny_dataset, split).episodes():
            dialgrid_env.reset(episode)
            for answer in episode.subgoal.answers:
                assert dialgrid_env.ask(answer.qtype, answer.noun) == answer.text
                compared += 1
    assert compared > 50


def test_live_grammar_answers_are_true_of_the_simulator(tiny_dataset, dialgrid_env):
    """Along random walks, each answer is the speaker's phrasing of facts computed a second way
    (minigrid's own view projection), and its words name the object's true colour."""
    from benchmarks.tasks.dialgrid.scripted import RandomAgent

    checked = 0
    for episode in load_split(tiny_dataset, "valid_unseen").episodes():
        env = dialgrid_env
        env.reset(episode)
        agent = RandomAgent(seed=5)
        agent.reset(env, episode)
        for _ in range(5):
            u = env.world
            for target in env.targets:
                first = next(t for t in env.targets if t.type == target.type)
                appearance = env.ask("appearance", target.type)
                assert language.colour_named(appearance) == first.color
                pos = world.position(u, first)
                if pos is None:
                    continue
                ahead, right = _second_route(u, pos)
                where = BINS.index(_bin_from_tangents(ahead, right))
                room = world.room_phrase(u, pos)
                expected = env.speaker.location_answer(
                    first.type, first.color, where, abs(ahead) + abs(right), room
                )
                assert env.ask("location", target.type) == expected
                checked += 1
            if env.step(agent.act(env, None)).done:
                break
    assert checked > 20


def test_template_data_are_the_first_dialgrids_byte_for_byte(tiny_template_dataset):
    """Digest of every traj_data.json and frame array of the tiny preset, as generated by the
    code before the grammar (commit 841dc22) with minigrid 3.3.0."""
    if metadata.version("minigrid") != "3.3.0":
        pytest.skip("the digest was taken with minigrid 3.3.0")
    h = hashlib.sha256()
    for path in sorted(tiny_template_dataset.rglob("traj_data.json")):
        h.update(str(path.relative_to(tiny_template_dataset)).encode())
        h.update(path.read_bytes())
        h.update(np.load(path.parent / "frames.npz")["frames"].tobytes())
    assert h.hexdigest() == "23d442c6695c61416ddbb5d25c845a1dce98ece829d7fa4c4883a22d48effd9c"


def test_a_speaker_survives_json():
    draw = Draw(np.random.default_rng(7), held_out=0.5)
    speaker = language.speaker(draw)
    again = Speaker.from_dict(json.loads(json.dumps(speaker.to_dict())))
    assert again == speaker
    assert again.location_answer("box", "grey", 2, 1, None) == speaker.location_answer(
        "box", "grey", 2, 1, None
    )


def test_draws_are_seen_only_at_rate_zero_and_held_out_only_at_one():
    forms = Forms(("a", "b"), ("c",))
    never = Draw(np.random.default_rng(0), 0.0)
    always = Draw(np.random.default_rng(0), 1.0)
    assert {never.pick("f", forms) for _ in range(50)} == {"a", "b"}
    assert {always.pick("f", forms) for _ in range(50)} == {"c"}
    assert always.take() == {"drawn": 50, "held_out": ["f"] * 50}
    assert always.take() == {"drawn": 0, "held_out": []}


def test_a_form_family_needs_both_parts_and_no_overlap():
    with pytest.raises(ValueError, match="at least one seen and one held-out"):
        Forms(("a",), ())
    with pytest.raises(ValueError, match="both seen and held out"):
        Forms(("a", "b"), ("b",))


def test_reading_the_grammar_back():
    assert language.mentions("Kindly set the scarlet sphere down by the gray crate") == [
        ("red", "ball"),
        ("grey", "box"),
    ]
    assert language.mentions("the key, lift it up") == [(None, "key")]
    assert language.colour_named("It is a navy chest.") == "blue"


def test_config_rejects_bad_language_and_rates():
    splits = (SplitSpec("train", ("GoToLocal",), 1, 0),)
    with pytest.raises(ValueError, match="language must be one of"):
        DialGridConfig(splits=splits, language="poetry")
    with pytest.raises(ValueError, match="looks must be one of"):
        DialGridConfig(splits=splits, looks="sepia")
    with pytest.raises(ValueError, match="noise must be in"):
        DialGridConfig(splits=splits, noise=1.5)
    with pytest.raises(ValueError, match="'train': held_out must be in"):
        SplitSpec("train", ("GoToLocal",), 1, 0, held_out=-0.1)
    assert preset("quick").split("valid_unseen").held_out == UNSEEN_HELD_OUT == 0.8
    assert preset("quick").split("train").held_out == 0.0


def test_a_scripted_agent_that_cannot_read_a_noun_stops(tiny_dataset, dialgrid_env):
    """A typing slip can make one of put-next's two nouns unreadable: the agent that picks its
    targets from the words stops at once instead of failing."""
    import dataclasses

    from benchmarks.tasks.dialgrid.scripted import NearestAgent
    from benchmarks.tasks.episodes import SubgoalEpisode
    from benchmarks.tasks.rollout import rollout

    episode = next(
        e
        for s in ("train", "valid_seen", "valid_unseen")
        for e in load_split(tiny_dataset, s).episodes()
        if e.trajectory.scene["verbs"][e.index] == "putnext"
    )
    misspelt = dataclasses.replace(episode.subgoal, instruction="put the blal next to the key")
    subgoals = list(episode.trajectory.subgoals)
    subgoals[episode.index] = misspelt
    traj = dataclasses.replace(episode.trajectory, subgoals=tuple(subgoals))
    outcome = rollout(dialgrid_env, SubgoalEpisode(traj, episode.index), NearestAgent())
    assert outcome.steps == 1 and not outcome.success
