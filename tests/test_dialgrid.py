"""dialgrid: expert and random scores, splits, determinism, resume, and the environment."""

import json
import os
import shutil
import signal
import subprocess
from pathlib import Path

import numpy as np
import pytest
from clirun import command, wait_for

from benchmarks.stats.metrics import summarize
from benchmarks.tasks import SPLITS, VectorEnv, create_task, load_split
from benchmarks.tasks.dialgrid.config import DialGridConfig, SplitSpec, preset
from benchmarks.tasks.dialgrid.env import DialGridEnv
from benchmarks.tasks.dialgrid.generate import DatasetMismatchError, generate
from benchmarks.tasks.dialgrid.scripted import (
    AskAppearanceAgent,
    ExpertAgent,
    NearestAgent,
    RandomAgent,
)
from benchmarks.tasks.dialgrid.world import (
    ACTION_INDEX,
    DROP,
    FORWARD,
    LEFT,
    PICKUP,
    RIGHT,
    TOGGLE,
)
from benchmarks.tasks.rollout import rollout, rollout_many


@pytest.mark.parametrize("split", SPLITS)
def test_expert_scores_one_and_random_scores_low(tiny_dataset, dialgrid_env, split):
    episodes = load_split(tiny_dataset, split).episodes()
    assert episodes
    expert = summarize([rollout(dialgrid_env, e, ExpertAgent()) for e in episodes])
    assert expert["sr"] == expert["pwsr"] == 1.0
    random = summarize([rollout(dialgrid_env, e, RandomAgent()) for e in episodes])
    assert random["sr"] < 0.5


def test_asking_for_appearance_resolves_ambiguity(tmp_path):
    # no typos: a misspelt noun is one the agent cannot read, so it would not ask about it
    train = (SplitSpec("train", ("GoToLocal",), 40, 0),)
    cfg = preset("tiny", ambiguity=1.0, typos=0.0, splits=train)
    generate(cfg, tmp_path, jobs=1, progress=False)
    env = DialGridEnv()
    vague = [e for e in load_split(tmp_path, "train").episodes() if e.subgoal.ambiguous]
    assert len(vague) >= 20
    nearest = summarize([rollout(env, e, NearestAgent()) for e in vague])
    asking = summarize([rollout(env, e, AskAppearanceAgent()) for e in vague])
    assert asking["sr"] >= nearest["sr"] + 0.25
    assert asking["questions_per_episode"] == 1.0 and nearest["questions_per_episode"] == 0.0


def test_splits_share_no_layouts_where_they_must_not(tiny_dataset):
    layouts = {
        s: {t.scene["layout"] for t in load_split(tiny_dataset, s).trajectories} for s in SPLITS
    }
    manifest = json.loads((tiny_dataset / "dataset.json").read_text())
    levels = {s: {i.rsplit("-", 1)[0] for i in ids} for s, ids in manifest["splits"].items()}
    assert not layouts["train"] & layouts["valid_unseen"]
    assert not levels["train"] & levels["valid_unseen"]  # held-out level configurations
    assert levels["train"] == levels["valid_seen"]
    assert not layouts["train"] & layouts["valid_seen"]
    assert not layouts["pseudo_valid"] & layouts["pseudo_test"]
    assert layouts["pseudo_valid"] | layouts["pseudo_test"] == layouts["valid_unseen"]


def _snapshot(root):
    out = {}
    for path in sorted(root.rglob("traj_data.json")):
        frames = np.load(path.parent / "frames.npz")["frames"]
        out[str(path.relative_to(root))] = (path.read_text(), frames.tobytes())
    return out


def test_generation_is_deterministic_across_job_counts(tmp_path, tiny_dataset):
    generate(preset("tiny"), tmp_path / "two", jobs=2, progress=False)
    assert _snapshot(tmp_path / "two") == _snapshot(tiny_dataset)


@pytest.mark.slow
def test_killed_generation_resumes_without_rewriting(tmp_path):
    out = tmp_path / "data"
    args = command("data", "--preset", "quick", "--out", out, "--jobs", 1, "--no-progress",
                   "--set", "scale=0.1")  # fmt: skip
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    def finished() -> list[Path]:  # a temporary .name.xxx folder is one still being written
        return [p for p in out.glob("train/*/traj_data.json") if not p.parent.name.startswith(".")]

    wait_for(lambda: len(finished()) >= 20, f"20 trajectories written in {out}/train", proc)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = {p.parent.name: os.stat(p).st_mtime_ns for p in finished()}
    assert 20 <= len(done) < 200
    assert not json.loads((out / "dataset.json").read_text())["complete"]
    with pytest.raises(ValueError, match="did not finish; run the same"):
        load_split(out, "train")
    # finish it with a smaller config would be refused; the same config resumes
    with pytest.raises(DatasetMismatchError, match="another config"):
        generate(preset("quick", scale=0.2), out, jobs=2, progress=False)
    manifest = generate(preset("quick", scale=0.1), out, jobs=2, progress=False)
    for name, mtime in done.items():  # finished folders were read, not written again
        assert os.stat(out / "train" / name / "traj_data.json").st_mtime_ns == mtime
    assert not list(out.glob("*/.*.*"))  # no temporary folders left behind
    whole = generate(preset("quick", scale=0.1), tmp_path / "whole", jobs=2, progress=False)
    assert manifest["splits"] == whole["splits"]
    some = sorted(done)[:5] + manifest["splits"]["pseudo_test"][:5]
    for name in some:
        split = "train" if name in done else "valid_unseen"
        a = (out / split / name / "traj_data.json").read_text()
        assert a == (tmp_path / "whole" / split / name / "traj_data.json").read_text()


def test_reset_replays_to_the_recorded_frame(tiny_dataset, dialgrid_env):
    for traj in load_split(tiny_dataset, "train").trajectories:
        frames = traj.frames()
        assert frames.shape[1:] == (56, 56, 3) and len(frames) == len(traj.low_actions) + 1
        for episode in traj.episodes():
            start = len(traj.prefix_actions(episode.index))
            np.testing.assert_array_equal(dialgrid_env.reset(episode), frames[start])


def test_failures_count_actions_that_change_nothing(tiny_dataset):
    walls = 0
    for episode in load_split(tiny_dataset, "train").episodes():
        env = DialGridEnv(max_steps=50, max_fails=3)
        env.reset(episode)
        u = env.world
        for _ in range(4):  # face an empty cell: picking up or toggling there changes nothing
            if u.grid.get(*u.front_pos) is None:
                break
            env.step(LEFT)
        if u.grid.get(*u.front_pos) is not None or u.carrying is not None:
            continue
        results = [env.step(TOGGLE), env.step(PICKUP), env.step(TOGGLE)]
        assert [r.failed for r in results] == [True, True, True]
        assert results[-1].done and results[-1].fails == 3 and not results[-1].success
        with pytest.raises(RuntimeError, match="episode is over"):
            env.step(FORWARD)
        env.reset(episode)
        for _ in range(4):  # face a wall: moving forward changes nothing
            front = u.grid.get(*u.front_pos)
            if front is not None and front.type == "wall":
                result = env.step(FORWARD)
                assert result.failed and result.fails == 1
                walls += 1
                break
            env.step(RIGHT)
    assert walls >= 1


def test_every_step_returns_the_frame_of_the_world_as_it_is(tiny_dataset):
    """The env draws each view of an episode once (a revisited pose with nothing picked up,
    dropped or toggled since shows the same view); every frame it returns must still be the
    view drawn afresh from the world, over random play that fails, turns back, carries and
    opens things, and one the caller can change without changing the next."""
    from benchmarks.tasks.dialgrid import world

    rng = np.random.default_rng(0)
    env = DialGridEnv(max_steps=40, max_fails=40)
    steps = failed = carried = drawn = 0
    for episode in load_split(tiny_dataset, "valid_unseen").episodes():  # looks, not just plain
        frame = env.reset(episode)
        while True:
            np.testing.assert_array_equal(frame, world.frame(env.world, env.tile, env.look))
            frame[:] = 0  # the caller's copy
            if env.done:
                break
            action = rng.choice([LEFT, RIGHT, FORWARD, FORWARD, PICKUP, DROP, TOGGLE])
            result = env.step(int(action))
            frame, steps, failed = result.frame, steps + 1, failed + result.failed
            carried += env.world.carrying is not None
        drawn += len(env._views)
    assert steps > 100 and failed > steps // 4 and carried > 0
    assert drawn < steps // 2  # most frames were views seen before


def test_stop_ends_the_episode(tiny_dataset, dialgrid_env):
    episode = load_split(tiny_dataset, "train").episodes()[0]
    dialgrid_env.reset(episode)
    result = dialgrid_env.step(ACTION_INDEX["<<stop>>"])
    assert result.done and not result.success and result.steps == 1


def test_vector_env_matches_one_at_a_time(tiny_dataset, dialgrid_env):
    episodes = load_split(tiny_dataset, "valid_unseen").episodes()
    single = [rollout(dialgrid_env, e, RandomAgent(seed=1)) for e in episodes]
    venv = VectorEnv(DialGridEnv, 4)
    assert rollout_many(venv, episodes, lambda: RandomAgent(seed=1)) == single


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="multiple of 7"):
        DialGridConfig(splits=(), frame_size=50)
    with pytest.raises(ValueError, match="unknown level 'Nope'"):
        DialGridConfig(splits=(SplitSpec("train", ("Nope",), 1, 0),))
    with pytest.raises(ValueError, match="unknown dialgrid preset 'huge'"):
        create_task("dialgrid").generate("huge", "/nonexistent")


def test_frame_size_is_configurable(tmp_path):
    cfg = preset("tiny", frame_size=21, splits=(SplitSpec("train", ("GoToLocal",), 1, 0),))
    generate(cfg, tmp_path, jobs=1, progress=False)
    traj = load_split(tmp_path, "train").trajectories[0]
    assert traj.frames().shape[1:] == (21, 21, 3)
    assert DialGridEnv().reset(traj.episodes()[0]).shape == (21, 21, 3)


def test_multi_room_levels_replay_and_keep_their_limits(tmp_path):
    cfg = preset("standard", splits=(SplitSpec("train", ("BossLevel", "GoToSeq"), 3, 0),))
    generate(cfg, tmp_path, jobs=1, progress=False)
    episodes = load_split(tmp_path, "train").episodes()
    assert max(e.expert_length for e in episodes) > 100 or len(episodes) > 5
    env = DialGridEnv()  # the limits come with the data: 600 steps for standard
    expert = summarize([rollout(env, e, ExpertAgent()) for e in episodes])
    assert expert["sr"] == expert["pwsr"] == 1.0
    assert env.max_steps == 600
    assert any("room" in a.text for e in episodes for a in e.subgoal.answers)


def test_a_damaged_dataset_file_is_named_with_its_fix(tmp_path, tiny_dataset):
    out = tmp_path / "data"
    shutil.copytree(tiny_dataset, out)
    manifest = out / "dataset.json"
    unfinished = {**json.loads(manifest.read_text()), "complete": False}
    manifest.write_text(json.dumps(unfinished)[:40])  # truncated by something not dialmat
    with pytest.raises(ValueError, match=r"dataset.json is damaged \(not valid JSON.*--restart"):
        generate(preset("tiny"), out, jobs=1, progress=False)
    # A finished trajectory's file, damaged, in a dataset whose generation goes on.
    manifest.write_text(json.dumps(unfinished))
    traj = sorted(out.glob("train/*/traj_data.json"))[0]
    traj.write_text("")
    with pytest.raises(
        ValueError,
        match=rf"traj_data.json is damaged \(empty\); delete .*{traj.parent.name} and run",
    ):
        generate(preset("tiny"), out, jobs=1, progress=False)
    shutil.rmtree(traj.parent)  # the fix it names: the same command makes the same dataset
    generate(preset("tiny"), out, jobs=1, progress=False)
    assert _snapshot(out) == _snapshot(tiny_dataset)
    # --restart replaces a damaged manifest without asking
    manifest.write_text("[1, 2]")
    generate(preset("tiny"), out, jobs=1, progress=False, overwrite=True)
    assert _snapshot(out) == _snapshot(tiny_dataset)


def test_generating_a_finished_dataset_again_writes_nothing(tiny_dataset):
    # Runs in parallel processes each call generate() on the shared dataset; a rewrite would
    # show a reader an unfinished manifest for a moment (a real failure of a parallel ablation).
    manifest = tiny_dataset / "dataset.json"
    before = manifest.stat().st_mtime_ns, manifest.read_text()
    again = create_task("dialgrid").generate("tiny", tiny_dataset, jobs=1, progress=False)
    assert (manifest.stat().st_mtime_ns, manifest.read_text()) == before
    assert again["complete"] is True


def test_the_listed_presets_are_the_configs_ones():
    """`dialmat tasks` lists DialGridTask.presets without building the task: they must be the
    names dialgrid.config generates."""
    from benchmarks.tasks.dialgrid import DialGridTask
    from benchmarks.tasks.dialgrid.config import PRESETS

    assert DialGridTask.presets == tuple(PRESETS)


def test_frames_are_minigrids_pov_render_in_the_look_pixel_for_pixel():
    """`world.frame` draws each tile once per look and puts cached tiles together; the frame it
    gives must be minigrid's own POV render with the look drawn over it, in every level, for
    every look (seen and held out), as the agent moves, carries and opens things."""
    from benchmarks.tasks.dialgrid import world
    from benchmarks.tasks.dialgrid.config import LEVELS
    from benchmarks.tasks.dialgrid.look import FLOORS, GAINS, PLAIN, Look

    looks = [PLAIN] + [
        Look(f, g) for f in (*FLOORS.seen, *FLOORS.held_out) for g in (GAINS.seen + GAINS.held_out)
    ]
    rng = np.random.default_rng(0)
    frames = carried = 0
    for level in LEVELS.values():
        env = level.make()
        world.quiet_reset(env, 0)
        for step in range(30):
            look = looks[step % len(looks)]
            expected = look.apply(env.get_frame(highlight=False, tile_size=8, agent_pov=True))
            np.testing.assert_array_equal(world.frame(env, 8, look), expected)
            frames, carried = frames + 1, carried + (env.carrying is not None)
            # mostly forward, so that the agent reaches things to pick up and open
            action = int(rng.choice([LEFT, RIGHT, FORWARD, FORWARD, PICKUP, TOGGLE]))
            _, _, term, trunc, _ = env.step(action)
            if term or trunc:
                world.quiet_reset(env, step + 1)
    assert frames == 30 * len(LEVELS) and carried > 0  # the carried object's cell was drawn


def test_unseen_scale_adds_unseen_trajectories_and_keeps_the_rest(tmp_path, tiny_dataset):
    """unseen_scale=2: valid_unseen doubles, its first trajectories and the other splits are
    the tiny dataset's own, file for file; a dataset whose manifest predates the field (so
    lacks it) is still the same dataset."""
    out = tmp_path / "more"
    generate(preset("tiny", unseen_scale=2.0), out, jobs=1, progress=False)

    def files(root, split):
        return {p.relative_to(root / split): p.read_bytes() for p in (root / split).rglob("*.json")}

    for split in ("train", "valid_seen"):
        assert files(out, split) == files(tiny_dataset, split)
    small, big = files(tiny_dataset, "valid_unseen"), files(out, "valid_unseen")
    assert len(big) == 2 * len(small) and all(big[k] == v for k, v in small.items())
    import shutil

    before = tmp_path / "before"
    shutil.copytree(tiny_dataset, before)
    manifest = json.loads((before / "dataset.json").read_text())
    del manifest["config"]["unseen_scale"]  # as written before the field existed
    (before / "dataset.json").write_text(json.dumps(manifest))
    stamp = (before / "dataset.json").stat().st_mtime_ns
    generate(preset("tiny"), before, jobs=1, progress=False)  # no mismatch error
    assert (before / "dataset.json").stat().st_mtime_ns == stamp  # finished: nothing rewritten
    with pytest.raises(ValueError, match="unseen_scale must be > 0"):
        preset("tiny", unseen_scale=0.0)
