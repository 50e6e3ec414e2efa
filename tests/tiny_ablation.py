"""The two-arm, two-seed tiny ablation that the launcher tests run under each launcher, and
what they compare of its runs. Its uninterrupted results, under the local launcher, are the
session fixture `tiny_ablation_results` (conftest), made once for test_local_launcher and
test_ray."""

from benchmarks.runner import ablate

SMALL = {"train.epochs": 1, "questioner.rl_episodes": 4}
RUNS = [("baseline", 0), ("baseline", 1), ("dialmat", 0), ("dialmat", 1)]


def tiny_config(data) -> ablate.AblationConfig:
    """baseline and dialmat, seeds 0 and 1, one epoch, on the dataset at `data`."""
    return ablate.AblationConfig(
        "tiny", ("baseline", "dialmat"), (0, 1), {**SMALL, "data": str(data)}
    )


def outcomes(results: dict) -> dict:
    """Per run, what it measured: its summary, every episode, its robust counts."""
    return {
        (r["variant"], r["seed"]): (r["summary"], r["episodes"], r.get("robust"))
        for r in results["runs"]
    }
