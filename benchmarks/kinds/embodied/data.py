"""A task's subgoal episodes -> the policy's `Demo`s and `PolicySpec`.

>>> from policies.data import CHOICES
>>> question_label((("appearance", "box"),), ("ball", "box"))
(2, 1)
>>> question_label((), ("ball", "box")) == (CHOICES.index("none"), -1)
True
"""

from __future__ import annotations

from collections.abc import Sequence

from benchmarks.tasks.base import Task
from benchmarks.tasks.episodes import SubgoalEpisode
from policies.data import CHOICES, Demo, Vocab, all_texts, qa_statement
from policies.policy import PolicySpec


def question_label(necessary, objects: Sequence[str]) -> tuple[int, int]:
    """The first necessary question as (choice index, object index); (none, -1) if there is none."""
    if not necessary:
        return 0, -1
    qtype, noun = necessary[0]
    return CHOICES.index(qtype), (objects.index(noun) if noun in objects else -1)


def demos_from_episodes(episodes: Sequence[SubgoalEpisode], task: Task) -> list[Demo]:
    """One `Demo` per episode: the frame before each expert action, actions and objects as
    indices into the task's vocabularies, the stored answers as QA statements."""
    demos: list[Demo] = []
    frames_of: dict[str, object] = {}  # one read of frames.npz per trajectory
    for ep in episodes:
        traj = ep.trajectory
        if traj.task_id not in frames_of:
            frames_of.clear()  # episodes of a trajectory come together; keep one in memory
            frames_of[traj.task_id] = traj.frames()
        frames = frames_of[traj.task_id]
        first_frame = {}
        for i, low in enumerate(traj.image_actions):
            first_frame.setdefault(low, i)
        low = [j for j, a in enumerate(traj.low_actions) if a.high_idx == ep.index]
        missing = [j for j in low if j not in first_frame]
        if missing:
            raise ValueError(
                f"{traj.path}: low actions {missing[:5]} of subgoal {ep.index} have no frame "
                f"(images[].low_idx); re-render the trajectory's frames"
            )
        actions, objects = [], []
        for j in low:
            a = traj.low_actions[j]
            if a.action not in task.actions:
                raise ValueError(
                    f"{traj.path}: action {a.action!r} is not in task {task.name!r}'s actions "
                    f"({', '.join(task.actions)})"
                )
            actions.append(task.actions.index(a.action))
            objects.append(task.objects.index(a.object) if a.object in task.objects else -1)
        sg = ep.subgoal
        demos.append(
            Demo(
                key=ep.key,
                instruction=sg.instruction,
                answers=tuple(qa_statement(a.qtype, a.noun, a.text) for a in sg.answers),
                frames=frames[[first_frame[j] for j in low]],
                actions=tuple(actions),
                objects=tuple(objects),
                question=question_label(sg.necessary, task.objects),
            )
        )
    return demos


def make_spec(variant: str, config, task: Task, demos: Sequence[Demo]) -> PolicySpec:
    """The performer's spec for a task, its vocabulary from the training demos' texts."""
    takes_object = sorted(
        {task.actions[a] for d in demos for a, o in zip(d.actions, d.objects) if o >= 0}
    )
    return PolicySpec(
        variant=variant,
        config=config,
        actions=tuple(task.actions),
        objects=tuple(task.objects),
        vocab=Vocab.build(all_texts(demos)),
        frame_shape=tuple(demos[0].frames.shape[1:]),
        object_actions=tuple(a for a in task.actions if a in takes_object),
    )
