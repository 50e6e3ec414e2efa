"""The ablation runner and its report, on the tiny preset: files, resume, refusals, CIs."""

import itertools
import json
import os
import signal
import struct
import subprocess
import sys

import numpy as np
import pytest
from clirun import command, wait_for

from benchmarks.cli import main
from benchmarks.config import RunConfig
from benchmarks.kinds.embodied.folder import read_run
from benchmarks.results import estimates, report
from benchmarks.runner import ablate
from policies.overrides import from_data

SMALL = {"train.epochs": 1, "questioner.rl_episodes": 4}


def _config(data, **kw):
    overrides = {**SMALL, "data": str(data)}
    base = dict(preset="tiny", variants=("baseline", "dialmat"), seeds=(0, 1), overrides=overrides)
    return ablate.AblationConfig(**{**base, **kw})


def test_bootstrap_ci_matches_every_resample_enumerated():
    values = [0.3, 0.4, 0.5]
    # Second route: the 27 equally likely resamples of 3 seeds are the bootstrap distribution
    # of the mean; its 2.5% and 97.5% quantiles (0.3 and 0.5: each extreme has mass 1/27).
    means = [np.mean(c) for c in itertools.product(values, repeat=3)]
    lo, hi = np.quantile(means, [0.025, 0.975], method="inverted_cdf")
    ci = estimates.bootstrap_ci(values, resamples=200_000, seed=1)
    assert ci == pytest.approx((lo, hi), abs=1e-9)
    narrow = estimates.bootstrap_ci([0.30, 0.31, 0.32, 0.33, 0.34, 0.35, 0.36, 0.37])
    assert 0.30 < narrow[0] < 0.335 < narrow[1] < 0.37
    assert estimates.bootstrap_ci([0.7]) == (0.7, 0.7)


def test_ablation_writes_table_csv_json_and_resumes(
    tiny_dataset, tmp_path, env, capsys, monkeypatch
):
    out = tmp_path / "results"
    results = ablate.ablate(_config(tiny_dataset), out, jobs=2, progress=False)
    assert [(r["variant"], r["seed"]) for r in results["runs"]] == [
        ("baseline", 0),
        ("baseline", 1),
        ("dialmat", 0),
        ("dialmat", 1),
    ]
    assert all(r["summary"]["episodes"] == len(r["episodes"]) > 0 for r in results["runs"])
    # Each worker (a forked process) ran exactly the config the parent resolved: its run.json
    # rebuilds it, and results.json records it.
    resolved = _config(tiny_dataset).runs()
    for entry in results["runs"]:
        key = (entry["variant"], entry["seed"])
        assert read_run(ablate.run_dir(out, *key)) == resolved[key]
        assert from_data(RunConfig, entry["config"]) == resolved[key]
    assert [v["label"] for v in results["variants"]] == ["Baseline", "DialMAT"]
    assert results["git_commit"] and results["versions"]["torch"]
    rows = estimates.table_rows(results)
    assert [r["variant"] for r in rows] == ["baseline", "dialmat"]  # the paper's order
    for row in rows:
        per_seed = [r["summary"]["sr"] for r in results["runs"] if r["variant"] == row["variant"]]
        assert row["sr"] == pytest.approx(np.mean(per_seed)) and row["seeds"] == 2
    csv_lines = (out / "results.csv").read_text().splitlines()
    assert csv_lines[0].startswith("variant,seed,episodes,sr,pwsr") and len(csv_lines) == 5
    assert "| Baseline (`baseline`) | 2 |" in (out / "results.md").read_text()
    # the paired differences: DialMAT against the baseline (no w/o MAT ran), SR and PWSR, and
    # robust accuracy at the clean point and at each radius of the ladder every arm shares
    pairs = results["comparisons"]
    radii = resolved["baseline", 0].eval.robust_radii
    metrics = ["sr", "pwsr", "acc", *(f"rob@{r:g}" for r in radii)]
    assert [(c["variant"], c["reference"], c["metric"]) for c in pairs] == [
        ("dialmat", "baseline", m) for m in metrics
    ]
    for metric in ("sr", "acc", f"rob@{radii[-1]:g}"):  # the same episodes, the same demos
        means = {r["variant"]: r[metric] for r in rows}
        delta = next(c["delta"] for c in pairs if c["metric"] == metric)
        assert delta == pytest.approx(means["dialmat"] - means["baseline"])
    table = (out / "results.md").read_text()
    assert "| DialMAT | Baseline | SR |" in table and "| DialMAT | Baseline | +" in table
    assert len((out / "comparisons.csv").read_text().splitlines()) == 1 + len(metrics)
    # The plot (`make` installs the plot extra): a PNG of 16 x 3.2 inches at 120 dpi, by hand
    # from plots.plot's layout: three panels (SR, PWSR, the paired SR difference), half an
    # inch per arm (2) plus 2.2 for the titles and legend.
    png = (out / "results.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    assert struct.unpack(">II", png[16:24]) == (16 * 120, round(3.2 * 120))

    # Killed after three runs: the fourth's result is missing. A rerun does only that one and
    # ends with the same results.
    kept = ablate.run_dir(out, "baseline", 0) / "eval" / "pseudo_test-learned.json"
    stamp = kept.stat().st_mtime_ns
    lost = ablate.run_dir(out, "dialmat", 1)
    (lost / "eval" / "pseudo_test-learned.json").unlink()
    (out / "results.json").unlink()
    again = ablate.ablate(_config(tiny_dataset), out, jobs=1, progress=False)
    assert kept.stat().st_mtime_ns == stamp
    assert again["runs"] == results["runs"]

    # The report re-renders from results.json alone.
    (out / "results.md").unlink()
    assert main(["report", str(out)]) == 0
    assert report.format_table(again) in capsys.readouterr().out
    assert (out / "results.md").exists()
    # Without matplotlib (no plot extra) every file but the plot still comes.
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # `import matplotlib` then fails
    (out / "results.png").unlink()
    written = report.render(again, out)
    assert [p.name for p in written] == ["results.md", "results.csv", "comparisons.csv"]
    assert not (out / "results.png").exists()


def test_workers_run_the_config_the_parent_resolved(tiny_dataset, tmp_path, env, register_plugin):
    """The preset is registered in this process only (no entry point), so a spawned worker that
    resolved a preset again would fail with "Unknown preset": it runs the config it is handed."""
    import benchmarks
    from benchmarks.presets import BUILTIN
    from policies.overrides import merge

    class HereOnly:
        @benchmarks.hookimpl
        def register_presets(self, register):
            register("tiny-here", merge(BUILTIN["tiny"][0], SMALL), description="", seeds=1)

    register_plugin(HereOnly(), "here-only")
    config = ablate.AblationConfig(
        "tiny-here", ("dialmat-no-mat",), (), {"data": str(tiny_dataset)}
    )
    results = ablate.ablate(config, tmp_path / "results", progress=False)
    (entry,) = results["runs"]
    assert entry["summary"]["episodes"] > 0 and config.seeds == (0,)
    folder = ablate.run_dir(tmp_path / "results", "dialmat-no-mat", 0)
    assert read_run(folder) == config.runs()[("dialmat-no-mat", 0)]


def test_a_folder_of_another_ablation_is_refused(tiny_dataset, tmp_path, env):
    out = tmp_path / "results"
    ablate.ablate(_config(tiny_dataset, variants=("baseline",), seeds=(0,)), out, progress=False)
    with pytest.raises(ablate.AblationFolderError, match="ablate.json is of .*differs in: seeds"):
        config = _config(tiny_dataset, variants=("baseline",), seeds=(0, 1))
        ablate.ablate(config, out, progress=False)
    config = _config(tiny_dataset, variants=("baseline",), seeds=(1,))
    restarted = ablate.ablate(config, out, restart=True, progress=False)
    assert [r["seed"] for r in restarted["runs"]] == [1]
    assert not ablate.run_dir(out, "baseline", 0).exists()


def test_a_folder_carried_without_its_runs_resumes_from_results_json(tiny_dataset, tmp_path, env):
    """ablate.json and the compact results.json alone (what a repository holds of a run longer
    than a session): the same ablation on another machine runs nothing again and ends with the
    same results, except for a run whose config has changed since, which runs again."""
    config = _config(tiny_dataset, variants=("baseline",), seeds=(0, 1))
    home = tmp_path / "home"
    whole = ablate.ablate(config, home, progress=False)
    carried = tmp_path / "carried"
    carried.mkdir()
    (carried / "ablate.json").write_bytes((home / "ablate.json").read_bytes())
    assert main(["report", str(home), "--compact", str(carried / "results.json")]) == 0

    again = ablate.ablate(config, carried, progress=False)
    assert again["runs"] == whole["runs"]
    assert not list(carried.glob("runs/*/performer"))  # nothing trained

    # A record whose config is not the one resolved now (here seed 1's lr, as if a preset's
    # table had changed since): that run alone runs again, and its entry is the true one.
    stale = tmp_path / "stale"
    stale.mkdir()
    (stale / "ablate.json").write_bytes((home / "ablate.json").read_bytes())
    record = json.loads((home / "results.json").read_text())
    record["runs"][1]["config"]["train"]["lr"] *= 2
    (stale / "results.json").write_text(json.dumps(record))
    third = ablate.ablate(config, stale, progress=False)
    assert [p.parent.name for p in stale.glob("runs/*/performer")] == ["baseline-s1"]
    assert third["runs"] == whole["runs"]

    # results.json of another ablation is refused by name, as ablate.json of one is
    other = tmp_path / "other"
    other.mkdir()
    (other / "results.json").write_bytes((home / "results.json").read_bytes())
    with pytest.raises(ablate.AblationFolderError, match=r"results.json is of .*differs in: seeds"):
        ablate.ablate(_config(tiny_dataset, variants=("baseline",), seeds=(0,)), other)


def test_bad_input_is_refused_before_any_work(tmp_path, env):
    out = str(tmp_path / "results")
    cases = [
        (["--variants", "baseline,dialmatt"], "Did you mean: dialmat"),
        (["--preset", "huge"], "Unknown preset 'huge'"),
        (["--set", "train.epochz=1"], "unknown config key 'train.epochz'. Did you mean: epochs"),
        (["--set", "train.epochs=1.5"], "train.epochs must be int, got 1.5"),
        (["--set", "policy.mat.txt.epz=1"], "'policy.mat.txt.epz'. Did you mean: eps"),
        (["--set", 'policy.mat={"eps": 0.5'], "malformed JSON"),
        (["--seeds", "0,x"], "--seeds wants comma-separated integers"),
        (["--questioner", "oracle"], "unknown questioner"),
        (["--seeds", "0,0"], "given twice"),
        (["--jobs", "0"], "--jobs must be >= 1"),
        (["--task", "dialgridd"], "Unknown task 'dialgridd'"),
        (["--task", "dialfred", "--data", out], "evaluates online, and task 'dialfred' has no"),
        (["--preset", "paper"], "are not on this machine"),  # CLIP ViT-L/14, before any work
    ]
    for extra, message in cases:
        with pytest.raises(SystemExit) as err:
            main(["ablate", "--out", out, *extra])
        assert message in str(err.value), (extra, str(err.value))
    assert not (tmp_path / "results").exists()
    with pytest.raises(SystemExit, match="does not exist"):
        main(["report", out])


def test_every_preset_is_a_valid_config():
    from benchmarks.config import PRESETS, resolve
    from benchmarks.kinds import get_kind
    from policies.variants import BUILTIN_VARIANTS

    for entry in PRESETS.entries():
        kind = get_kind(entry.kind)
        for variant in BUILTIN_VARIANTS if entry.kind == "embodied" else entry.variants:
            kind.resolve(entry.name, variant, 0)  # raises on a bad field or value
    paper = resolve("paper", "dialmat").policy
    assert paper.d_model == 768 and ("clip-text", "arch", "ViT-L-14") in paper.encoder_options
    assert resolve("standard", "dialmat").task.preset == "standard"


def test_an_ablation_runs_its_presets_variants_unless_told(register_plugin):
    """quick runs the paper's five Table 1 rows; a preset that says nothing runs every built-in;
    --variants all runs every registered one; a preset's variants are checked at registration."""
    import benchmarks
    from benchmarks.cli.ablate import _variants
    from benchmarks.config import preset_info
    from mat.shared.registry import UnknownNameError
    from policies.variants import BUILTIN_VARIANTS, PAPER_VARIANTS

    table1 = ("baseline", "dialmat-no-mat", "dialmat-clip-text", "dialmat-mat-action", "dialmat")
    assert ablate.AblationConfig().variants == table1 == preset_info("quick").variants
    assert PAPER_VARIANTS == table1  # the variants with the paper's numbers: its five rows
    assert ablate.AblationConfig("tiny").variants == BUILTIN_VARIANTS
    # every built-in once (an ablation refuses a variant given twice), Table 1's among them
    assert len(set(BUILTIN_VARIANTS)) == len(BUILTIN_VARIANTS)
    assert set(table1) < set(BUILTIN_VARIANTS)
    assert ablate.AblationConfig("quick", ("dialmat",)).variants == ("dialmat",)
    assert _variants("all") == BUILTIN_VARIANTS and _variants(None) == ()

    class NoVariants:
        @benchmarks.hookimpl
        def register_presets(self, register):
            register("empty", {}, description="", variants=())

    register_plugin(NoVariants(), "no-variants")
    with pytest.warns(UserWarning, match="variants must be a non-empty tuple"):
        with pytest.raises(UnknownNameError, match="Unknown preset 'empty'"):
            preset_info("empty")


def test_ablate_help_has_examples(capsys):
    with pytest.raises(SystemExit):
        main(["ablate", "--help"])
    text = capsys.readouterr().out
    assert "examples:" in text and "dialmat report" in text
    # ablate.json holds the config as data, and a rerun compares it with what it reads back:
    # it must come back from JSON equal (tuples as lists, --set keys nested)
    config = ablate.AblationConfig("tiny", ("baseline",), (0, 2), {"train.epochs": 1})
    data = {
        "preset": "tiny",
        "variants": ["baseline"],
        "seeds": [0, 2],
        "overrides": {"train": {"epochs": 1}},
        "split": "pseudo_test",
        "questioner": "learned",
    }
    assert json.loads(json.dumps(config.to_dict())) == config.to_dict() == data  # fmt: skip


@pytest.mark.slow
def test_a_killed_ablation_resumes_to_the_table_of_an_uninterrupted_one(
    tiny_dataset, tmp_path, env
):
    """A real SIGKILL of the whole process group (the CLI and its workers) while runs are in
    flight; the same command then finishes, and every run's episodes and the printed table
    equal those of an ablation that was never interrupted."""

    def cmd(out):
        sets = [a for k, v in SMALL.items() for a in ("--set", f"{k}={v}")]
        return command("ablate", "--preset", "tiny", "--out", out, "--data", tiny_dataset,
                       "--variants", "baseline,dialmat", "--seeds", "0,1", "--jobs", "2",
                       "--no-progress", *sets)  # fmt: skip

    whole, killed = tmp_path / "whole", tmp_path / "killed"
    printed = subprocess.run(cmd(whole), env=env, check=True, capture_output=True, text=True)
    proc = subprocess.Popen(
        cmd(killed), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        start_new_session=True,
    )  # fmt: skip
    first = killed / "runs" / "dialmat-s0" / "eval" / "pseudo_test-learned.json"
    wait_for(first.exists, f"a first finished run, {first}", proc, poll=0.01)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    finished = sorted(p.parent.parent.name for p in killed.glob("runs/*/eval/*.json"))
    assert 1 <= len(finished) < 4, finished  # killed with runs still to do
    again = subprocess.run(cmd(killed), env=env, check=True, capture_output=True, text=True)
    assert again.stdout == printed.stdout  # the same table
    a, b = (json.loads((d / "results.json").read_text()) for d in (whole, killed))
    assert a["runs"] == b["runs"] and len(a["runs"]) == 4


def test_the_shared_stage_caches_what_a_capped_run_reads(tiny_dataset, tmp_path, env):
    """With train.max_demos, the features the ablation computes once are those of the capped
    training set, so a run's own tables read the cache and encode nothing."""
    from benchmarks.config import home as dialmat_home
    from benchmarks.kinds import embodied
    from benchmarks.kinds.embodied.data import demos_from_episodes
    from benchmarks.tasks import create_task
    from policies.data import Vocab, all_texts, cap_demos
    from policies.features import FeatureTables, Featurizer

    overrides = {**SMALL, "train.max_demos": 5, "data": str(tiny_dataset)}
    config = _config(tiny_dataset, overrides=overrides)
    configs = list(config.runs().values())
    splits = embodied.feature_splits(config.split, configs[0])
    assert splits == ("train", "pseudo_valid", "pseudo_test")  # robust accuracy reads its demos
    embodied.features(create_task("dialgrid"), configs, splits, progress=False)
    cache = dialmat_home() / "features"
    written = sorted(cache.rglob("*"))
    task = create_task("dialgrid")
    train = demos_from_episodes(task.load(tiny_dataset, "train").episodes(), task)
    capped = cap_demos(train, 5)
    assert 5 == len(capped) < len(train)
    test = demos_from_episodes(task.load(tiny_dataset, "pseudo_test").episodes(), task)
    for cfg in configs:
        featurizer = Featurizer(cfg.policy, Vocab.build(all_texts(capped)))
        FeatureTables(featurizer, capped, cache)
        FeatureTables(featurizer, test, cache)
    assert sorted(cache.rglob("*")) == written  # every table was a cache hit


def test_report_with_another_ablations_arms_pairs_them(tiny_dataset, tmp_path, env, capsys):
    """A sweep's points share one reference arm: `report A --with B` pairs A's arms with B's as
    if one ablation had run them all, and refuses what cannot be merged."""
    both = tmp_path / "both"
    combined = ablate.ablate(_config(tiny_dataset, seeds=(0,)), both, jobs=2, progress=False)
    for variant in ("baseline", "dialmat"):  # each arm as an ablation of its own
        part = json.loads((both / "results.json").read_text())
        part["config"]["variants"] = [variant]
        part["variants"] = [v for v in part["variants"] if v["name"] == variant]
        part["runs"] = [r for r in part["runs"] if r["variant"] == variant]
        del part["comparisons"]
        (tmp_path / variant).mkdir()
        (tmp_path / variant / "results.json").write_text(json.dumps(part))
    dialmat, baseline = str(tmp_path / "dialmat"), str(tmp_path / "baseline")
    assert main(["report", dialmat, "--with", baseline, "--results-format", "json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["comparisons"] == combined["comparisons"] != []
    table = (tmp_path / "dialmat" / "results.md").read_text()
    assert "| DialMAT | Baseline | SR |" in table
    assert table.index("| Baseline (") < table.index("| DialMAT (")  # the paper's order
    with pytest.raises(SystemExit, match=r"dialmat: variants \['dialmat'\] are in both"):
        main(["report", dialmat, "--with", dialmat])
    other = json.loads((tmp_path / "baseline" / "results.json").read_text())
    other["config"]["split"] = "pseudo_valid"
    (tmp_path / "baseline" / "results.json").write_text(json.dumps(other))
    with pytest.raises(SystemExit, match="baseline: split 'pseudo_valid', but these results are"):
        main(["report", dialmat, "--with", baseline])
