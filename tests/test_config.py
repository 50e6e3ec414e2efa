"""The run config: overrides at any depth reach the object that uses them, siblings untouched;
errors name the dotted path; a run's config survives JSON; presets and variants are tables."""

import dataclasses
import json
import re
import shlex
from pathlib import Path

import numpy as np
import pytest

from benchmarks.cli import build_parser
from benchmarks.cli.common import run_overrides
from benchmarks.config import RunConfig, resolve
from benchmarks.kinds.embodied.data import make_spec
from benchmarks.tasks import create_task
from mat import MomentConfig
from policies.config import MAT_SITES, MatConfig, PolicyConfig, TrainConfig
from policies.data import Demo
from policies.overrides import (
    ConfigError,
    apply,
    check_keys,
    differences,
    from_data,
    parse_assignments,
    to_data,
)
from policies.policy import Performer
from policies.train import make_mat

ROOT = Path(__file__).resolve().parent.parent
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]  # what users read


def cli_config(*argv, command="train"):
    """The config `dialmat train` resolves from these arguments: the CLI's own route."""
    args = build_parser().parse_args([command, "--out", "unused", *argv])
    return resolve(args.preset, getattr(args, "variant", "dialmat"), 0, run_overrides(args))


def field(config, dotted):
    """The value at a dotted path; inside a keyed table (encoders, encoder_options) the rest
    of the path is the row's keys."""
    parts = dotted.split(".")
    while parts:
        if isinstance(config, tuple) and config and isinstance(config[0], tuple):
            (value,) = [row[-1] for row in config if list(row[:-1]) == parts]
            return value
        config = getattr(config, parts.pop(0))
    return config


def mat_sites_of(config):
    """The MomentPerturbations training builds for this config (the objects that use it)."""
    task = create_task("dialgrid")
    demo = Demo("t", "go to the ball", (), np.zeros((1, 56, 56, 3), np.uint8), (0,), (-1,))
    performer = Performer(make_spec(config.variant, config.policy, task, [demo]))
    sites, _ = make_mat(performer.model, performer.spec, config.train.seed)
    try:
        return {name: site.config for name, site in sites.items()}
    finally:
        for site in sites.values():
            site.remove()


def test_the_step_size_survives_a_radius_override_at_every_depth():
    """The regression: {"eps": 0.5} over the quick preset used to reset step_size to 1.0."""
    quick = resolve("quick", "dialmat").policy.mat
    assert {s.step_size for s in quick.on().values()} == {0.3}
    for argv in (
        ["--set", 'policy.mat={"eps": 0.5}'],  # depth 2, a JSON object merged in
        ["--set", "policy.mat.eps=0.5"],  # depth 3 through the sites' broadcast
        ["--set", 'policy={"mat": {"eps": 0.5}}'],  # depth 1
    ):
        sites = mat_sites_of(cli_config(*argv))
        assert set(sites) == set(MAT_SITES)
        for site in sites.values():
            assert (site.eps, site.step_size, site.betas) == (0.5, 0.3, (0.9, 0.999)), argv


def test_one_site_gets_its_own_radius_and_the_others_keep_theirs():
    config = cli_config("--set", "policy.mat.txt.eps=0.7", "--set", "policy.mat.act.step_size=0.1")
    sites = mat_sites_of(config)
    assert (sites["txt"].eps, sites["txt"].step_size) == (0.7, 0.3)
    assert (sites["act"].eps, sites["act"].step_size) == (0.3, 0.1)
    assert (sites["ans"].eps, sites["img"].eps) == (0.3, 0.3)
    only_act = mat_sites_of(
        cli_config("--variant", "dialmat-mat-action", "--set", "policy.mat.txt.eps=2")
    )
    assert list(only_act) == ["act"] and only_act["act"].eps == 0.3  # txt is off there


def test_training_fields_at_depth_two_keep_their_siblings():
    quick = resolve("quick", "dialmat")
    config = cli_config("--set", "train.epochs=4", "--set", "questioner.rl_batch=8")
    assert dataclasses.replace(config.train, epochs=3) == quick.train
    assert dataclasses.replace(config.questioner, rl_batch=16) == quick.questioner
    assert config.policy == quick.policy and config.eval == quick.eval
    listed = cli_config(
        "--set", "train.milestones=[0.5, 0.9]", "--set", 'policy.text=["clip-text"]'
    )
    assert listed.train.milestones == (0.5, 0.9) and listed.policy.text == ("clip-text",)
    task = cli_config("--task", "dialfred", "--data", "/some/folder")
    assert (task.task.name, task.task.preset, task.data) == ("dialfred", "quick", "/some/folder")


def _readme_overrides():
    """Every `--set KEY=VALUE` the README and the docs show, parsed as a shell would."""
    text = "\n".join(page.read_text() for page in PAGES)
    found = re.findall(r"--set\s+('[^']*'|\"[^\"]*\"|\S+?)(?=[\s`]|$)", text)
    pairs = {shlex.split(token)[0] for token in found}
    return sorted(p for p in pairs if re.match(r"[a-z_]+[.=]", p))  # not the KEY=VALUE prose


def test_the_docs_show_overrides():  # else the test below would check nothing, silently
    assert len(_readme_overrides()) >= 5


@pytest.mark.parametrize("pair", _readme_overrides())
def test_every_override_the_docs_show_reaches_its_field(pair):
    key, _, text = pair.partition("=")
    value = json.loads(text) if text[:1] in '{["0123456789-' or text in ("true", "false") else text
    config = cli_config("--set", pair)
    expected = [(key, value)]
    while any(isinstance(v, dict) for _, v in expected):  # a JSON object: each of its leaves
        expected = [
            (f"{k}.{sub}", v2) if isinstance(v, dict) else (k, v)
            for k, v in expected
            for sub, v2 in (v.items() if isinstance(v, dict) else [(None, None)])
        ]
    changed = []
    for dotted, want in expected:
        head, _, leaf = dotted.rpartition(".")
        if head == "policy.mat" and leaf not in [f.name for f in dataclasses.fields(MatConfig)]:
            paths = [f"policy.mat.{site}.{leaf}" for site in MAT_SITES]  # every site
        else:
            paths = [dotted]
        changed += paths
        for path in paths:
            got = field(config, path)
            got = list(got) if isinstance(got, tuple) else got
            assert got == want, (pair, path, got)
            site, _, leaf = path.removeprefix("policy.mat.").partition(".")
            if path.startswith("policy.mat.") and site in config.policy.mat.sites:
                # and the MomentPerturbation training builds for that site has it
                assert getattr(mat_sites_of(config)[site], leaf) == want, (pair, path)
    # and nothing else moved: every other field is the preset's
    quick = resolve("quick", "dialmat")
    for moved in differences(to_data(config), to_data(quick)):
        table = field(config, moved)
        if isinstance(table, tuple) and table and isinstance(table[0], tuple):  # keyed rows
            rows = {".".join([moved, *row[:-1]]): row[-1] for row in table}
            before = {".".join([moved, *row[:-1]]): row[-1] for row in field(quick, moved)}
            moved_rows = {k for k in rows.keys() | before.keys() if rows.get(k) != before.get(k)}
            assert moved_rows <= set(changed), (pair, moved_rows)
        elif moved == "data":  # the default data folder follows the task's preset
            assert any(c.startswith("task.") for c in changed), (pair, moved)
        else:
            assert moved in changed, (pair, moved)


def test_errors_name_the_dotted_path_the_type_and_the_choices():
    # policy.mat's keys: its own fields and, broadcast to every site, a site config's
    mat_keys = {f.name for cls in (MatConfig, MomentConfig) for f in dataclasses.fields(cls)}
    mat_valid = ", ".join(sorted(mat_keys))
    cases = [
        ({"policy.mat.txt.epz": 1}, "unknown config key 'policy.mat.txt.epz'. Did you mean: eps?"),
        ({"train.epoch": 3}, "unknown config key 'train.epoch'. Did you mean: epochs?"),
        ({"trian.epochs": 3}, "Did you mean: train"),
        ({"train.epochs": "three"}, "train.epochs must be int, got 'three' (str)"),
        ({"train.lr": True}, "train.lr must be float, got True"),
        ({"policy.mat.sites": "act"}, "policy.mat.sites must be tuple[str, ...]"),
        ({"policy.mat.img.eps": -1}, "policy.mat.img: MAT config: eps must be a number > 0"),
        ({"policy.heads": 5}, "policy: d_model must be a multiple of heads"),
        ({"policy.mat.sites": ["txt", "hands"]}, "unknown MAT sites ['hands']"),
        ({"policy.mat.method": "freelbb"}, "Unknown perturbation 'freelbb'. Did you mean: freelb?"),
        (
            {"policy.mat.method": "freelb", "policy.mat.options.norm": "l3"},
            "FreeLB config: unknown norm 'l3'; valid: l2, linf",
        ),
        (
            {"policy.mat.options.adv_lr": 0.1},
            "mat.options ('moment'): MomentPerturbation: unknown option(s) adv_lr; valid: eps",
        ),
        (
            {"policy.mat.freelb.adv_lr": 0.1},
            f"unknown config key 'policy.mat.freelb'. Valid keys there: {mat_valid}",
        ),
        (
            {"policy.mat.options.budget": -1},
            "MomentPerturbation config: budget must be a number > 0",
        ),
    ]
    for overrides, message in cases:
        with pytest.raises(ConfigError) as err:
            resolve("quick", "dialmat", 0, overrides)
        assert message in str(err.value), (overrides, str(err.value))
    with pytest.raises(ConfigError, match="malformed JSON"):
        parse_assignments(['policy.mat={"eps": 0.5'])
    with pytest.raises(ConfigError, match="KEY=VALUE"):
        parse_assignments(["policy.mat.eps"])
    assert parse_assignments(["policy.answers=pooled"]) == {"policy": {"answers": "pooled"}}


def test_apply_merges_and_replaces_as_written():
    # By hand: a mapping merges into a dataclass field, anything else replaces the value.
    cfg = PolicyConfig(mat=MatConfig(txt=MomentConfig(eps=0.3, step_size=0.3)))
    out = apply(cfg, {"mat": {"txt": {"eps": 0.5}, "steps": 3}, "d_model": 96})
    assert (out.mat.txt.eps, out.mat.txt.step_size, out.mat.steps, out.d_model) == (0.5, 0.3, 3, 96)
    assert out.mat.ans == cfg.mat.ans and out.heads == cfg.heads
    replaced = apply(cfg, {"mat": MatConfig(sites=("img",))})
    assert replaced.mat == MatConfig(sites=("img",))
    check_keys(PolicyConfig, {"mat.eps": 0.1, "d_model": 32})  # no cross-field check here
    with pytest.raises(ConfigError, match="'policy.mat.nope'"):
        check_keys(PolicyConfig, {"mat.nope": 1}, "policy")


def test_a_method_and_its_config_are_set_from_the_command_line():
    overrides = parse_assignments(["policy.mat.method=freelb", "policy.mat.options.adv_lr=0.01"])
    config = resolve("quick", "dialmat", 0, overrides).policy.mat
    assert config.method == "freelb" and config.site_config("txt").adv_lr == 0.01
    assert resolve("quick", "dialmat-smart", 0, {}).policy.mat.site_config("act").norm_p == "inf"
    # budget= beside an option: the budget maps the rest, the option given wins.
    overrides["policy"]["mat"]["options"]["budget"] = 0.05
    config = resolve("quick", "dialmat", 0, overrides).policy.mat.site_config("img")
    assert (config.adv_lr, config.max_norm, config.init_mag) == (0.01, 0.05, 0.05 * 3**0.5)
    # For MAT the options apply over every site's own config, which must not say otherwise:
    # quick's sites have eps 0.3, so a budget of 0.02 beside them is refused, naming both.
    moment = resolve("quick", "dialmat", 0, {"policy.mat.options.radius": "relative"}).policy.mat
    assert {(c.eps, c.radius) for c in moment.on().values()} == {(0.3, "relative")}
    with pytest.raises(ConfigError, match=r"sets eps=0.02 \(by budget\).*mat.txt.eps is 0.3"):
        resolve("quick", "dialmat", 0, {"policy.mat.options.budget": 0.02})
    with pytest.raises(ConfigError, match=r"mat.img.eps is 0.01"):
        resolve("decisive", "dialmat", 0, {"policy.mat.img.eps": 0.01})
    with pytest.raises(ConfigError, match="'random' sets direction='random' itself"):
        resolve(
            "quick",
            "dialmat",
            0,
            {"policy.mat.method": "random", "policy.mat.options": {"direction": "moment"}},
        )
    random = resolve("quick", "dialmat-random", 0, {}).policy.mat
    assert random.method == "moment" and random.site_config("img").direction == "random"


def test_a_config_rebuilds_identically_from_its_json():
    for preset in ("quick", "standard", "paper", "tiny"):
        for variant in ("baseline", "dialmat-mat-action", "dialmat", "dialmat-smart"):
            config = resolve(preset, variant, 3, {"policy.mat.txt.eps": 0.25})
            again = from_data(RunConfig, json.loads(json.dumps(to_data(config))))
            assert again == config and again.policy.encoder_options == config.policy.encoder_options
    with pytest.raises(ConfigError, match="unknown config key 'policy.colour'"):
        from_data(RunConfig, {"variant": "x", "preset": "y", "policy": {"colour": 1}})


def test_defaults_are_the_papers_and_presets_are_tables_over_them():
    paper, quick = resolve("paper", "dialmat"), resolve("quick", "dialmat")
    assert (paper.policy.d_model, paper.policy.heads, paper.policy.input_dropout) == (768, 12, 0.3)
    assert (paper.train, paper.questioner.hidden) == (TrainConfig(seed=0), 512)
    assert paper.policy.grid_attention is False  # the paper's plain [h_cimg; h_res]
    assert {s.eps for s in paper.policy.mat.on().values()} == {1.0}  # the paper's unit step
    assert quick.policy.encoder_for("resnet") == "tiny-resnet" and quick.train.epochs == 3
    assert PolicyConfig().encoder_for("resnet") == "resnet"
    from benchmarks.config import preset_info

    assert [preset_info(p).seeds for p in ("quick", "standard", "paper", "tiny")] == [3, 5, 3, 2]


def test_fields_the_flags_own_are_not_overrides():
    for key in ("train.seed", "seed", "variant", "questioner.seed"):
        with pytest.raises(ConfigError, match="is not an override"):
            resolve("quick", "dialmat", 0, {key: 1})
    config = resolve("quick", "dialmat", 7)
    assert config.seed == config.train.seed == config.questioner.seed == 7


def test_keyed_rows_merge_by_role_and_option():
    """`encoders` (role -> encoder) and `encoder_options` (role -> option -> value) are tables:
    a mapping merges into them row by row; a list replaces them whole."""
    quick = resolve("quick", "dialmat").policy
    merged = cli_config("--set", "policy.encoder_options.clip-text.seed=3").policy
    assert merged.encoder_options == (("resnet", "output_stride", 8), ("clip-text", "seed", 3))
    changed = cli_config("--set", "policy.encoder_options.resnet.output_stride=16").policy
    assert changed.options_for("resnet") == {"output_stride": 16}
    swapped = cli_config("--set", "policy.encoders.resnet=resnet").policy
    assert swapped.encoder_for("resnet") == "resnet"
    assert swapped.encoder_for("deberta") == quick.encoder_for("deberta") == "tiny-deberta"
    whole = cli_config("--set", 'policy.encoder_options=[["resnet", "seed", 1]]').policy
    assert whole.encoder_options == (("resnet", "seed", 1),)
    with pytest.raises(ConfigError, match="policy.encoder_options.resnet must be 1 more level"):
        cli_config("--set", "policy.encoder_options.resnet=3")


def test_a_sites_own_value_wins_over_the_all_sites_value_in_any_order():
    for argv in (
        ["--set", "policy.mat.txt.eps=0.5", "--set", "policy.mat.eps=0.4"],
        ["--set", "policy.mat.eps=0.4", "--set", "policy.mat.txt.eps=0.5"],
    ):
        mat = cli_config(*argv).policy.mat
        assert (mat.txt.eps, mat.ans.eps, mat.img.eps, mat.act.eps) == (0.5, 0.4, 0.4, 0.4), argv


def test_the_preset_help_names_every_built_in_preset():
    import argparse

    from benchmarks.cli.common import add_run_options
    from benchmarks.presets import BUILTIN

    parser = argparse.ArgumentParser()
    add_run_options(parser, "out")
    (action,) = [a for a in parser._actions if "--preset" in a.option_strings]
    named = set(action.help.replace(",", " ").split())
    assert set(BUILTIN) <= named, set(BUILTIN) - named


def test_a_presets_arms_give_one_variant_its_own_overrides(register_plugin):
    """`arms`: a table over the preset's for one variant, after the variant's own and before
    --set (which still wins); arms for a variant the preset does not run are refused."""
    import benchmarks
    from benchmarks.config import preset_info
    from mat.shared.registry import UnknownNameError

    class Arms:
        @benchmarks.hookimpl
        def register_presets(self, register):
            budget = {"policy": {"mat": {"options": {"budget": 0.03}}}}
            register(
                "tiny-arms", {"train": {"epochs": 2}}, description="", variants=("dialmat-freelb",
                "dialmat-smart"), arms={"dialmat-freelb": budget, "dialmat-smart": {"train":
                {"epochs": 5}}},
            )  # fmt: skip

    register_plugin(Arms(), "arms")
    freelb = resolve("tiny-arms", "dialmat-freelb")
    assert freelb.policy.mat.site_config("txt").max_norm == 0.03 and freelb.train.epochs == 2
    assert resolve("tiny-arms", "dialmat-smart").train.epochs == 5
    assert resolve("tiny-arms", "dialmat").policy.mat.options == ()  # no arm of its own
    over = resolve("tiny-arms", "dialmat-smart", overrides={"train.epochs": 7})
    assert over.train.epochs == 7

    class Stray:
        @benchmarks.hookimpl
        def register_presets(self, register):
            register("tiny-stray", {}, description="", variants=("dialmat",),
                     arms={"dialmat-r3f": {"train": {"epochs": 1}}})  # fmt: skip

    register_plugin(Stray(), "stray")
    with pytest.warns(UserWarning, match="does not run: dialmat-r3f"):
        with pytest.raises(UnknownNameError, match="Unknown preset 'tiny-stray'"):
            preset_info("tiny-stray")


def test_a_preset_names_its_ablations_references():
    from benchmarks.config import preset_info

    assert preset_info("decisive").references == ("dialmat-no-mat", "dialmat-random")
    assert preset_info("quick").references == ()  # the runner's default: w/o MAT, the baseline
