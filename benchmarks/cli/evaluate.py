"""`dialmat eval`: a trained run evaluated online on a split, the oracle answering."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from benchmarks.cli.common import add_parser as add_command
from benchmarks.cli.common import add_progress


def add_parser(sub) -> None:
    ev = add_command(
        sub,
        "eval",
        "evaluate a trained run online on a split",
        """\
examples:
  dialmat eval --run runs/dialmat-0 --split pseudo_test
                                    online, the oracle answering the learned Questioner
  dialmat eval --run runs/dialmat-0 --questioner never
                                    the same performer, never asking
  dialmat eval --run runs/dialmat-0 --split pseudo_valid --loss
                                    also the teacher-forced loss it was selected by
  dialmat eval --run runs/dialmat-0 --data /new/place/of/the/data --restart
                                    evaluate again, its dataset moved since training
""",
    )
    ev.add_argument("--run", required=True, help="a run folder made by dialmat train")
    ev.add_argument(
        "--split", default="pseudo_test", help="pseudo_test (default), pseudo_valid, ..."
    )
    ev.add_argument(
        "--questioner", default="learned", help="learned (default), never, all or appearance"
    )
    ev.add_argument("--episodes", type=int, default=None, help="only the first N episodes")
    ev.add_argument("--envs", type=int, default=None, help="episodes stepped together")
    ev.add_argument(
        "--loss", action="store_true", help="also the teacher-forced loss on the split's demos"
    )
    ev.add_argument("--device", default="cpu", help="cpu (default) or cuda")
    ev.add_argument(
        "--data", default=None, help="where the run's dataset is now, if it moved since training"
    )
    ev.add_argument(
        "--restart", action="store_true", help="evaluate again, even if this evaluation was done"
    )
    ev.add_argument("--json", metavar="PATH", help="also write the result there ('-': stdout)")
    add_progress(ev)
    ev.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from benchmarks.infra.folders import check_file_out
    from benchmarks.kinds.embodied.evaluate import eval_run
    from mat.shared.atomic import atomic_write_json

    if args.json and args.json != "-":  # before the evaluation, which may take minutes
        check_file_out(Path(args.json), "--json")
    result = eval_run(
        args.run,
        args.split,
        args.questioner,
        args.episodes,
        args.envs,
        args.progress,
        args.loss,
        args.device,
        args.data,
        args.restart,
    )
    from benchmarks.stats.metrics import robust_metric

    s = result["summary"]
    if args.json == "-":
        print(json.dumps(result, indent=2))
        return 0
    variant = result["run"]["config"]["variant"]
    print(
        f"{variant} on {args.split} ({s['episodes']} episodes, questioner "
        f"{args.questioner}): SR {s['sr']:.3f}  PWSR {s['pwsr']:.3f}  "
        f"questions/episode {s['questions_per_episode']:.2f}  "
        f"invalid {s['invalid_question_rate']:.2f}"
        + (f"  loss {s['loss']:.4f}" if args.loss else "")
    )
    if "robust" in result:  # the accuracy under attack, on all four input projections
        radii = result["robust"]["attack"]["radii"]
        at = "  ".join(f"{r:g} r {s[robust_metric(r)]:.3f}" for r in radii)
        print(f"robust accuracy on its expert demos: clean {s['acc']:.3f}  {at}")
    if args.json:
        atomic_write_json(args.json, result)
    return 0
