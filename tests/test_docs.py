"""The README and the documentation site say what the code does: every code block runs or is
checked, the layout names the tree, and the README's headline numbers are the results pages'.

Per page (the README, the CHANGELOG and every page under docs/): each ```python block runs, in
order, in one scope, in a temporary folder; each ```bash line that runs `dialmat` is parsed by
the real command-line parser and the presets, variants, tasks, splits and `--set` overrides it
names are looked up in their registries; `make X` names a Makefile target; ```toml parses;
```text is output and is not run. Any other fence, or none, fails.
"""

import importlib
import importlib.util
import math
import re
import shlex
import subprocess
import sys
import types
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
CHANGELOG = ROOT / "CHANGELOG.md"
DOCS = ROOT / "docs"
PAGES = [README, CHANGELOG, *sorted(DOCS.rglob("*.md"))]
LANGUAGES = ("python", "bash", "sh", "text", "toml")  # sh: a whole script (sbatch)
FENCE = re.compile(r"^```(\S*)\n(.*?)^```$", re.M | re.S)


def name(page: Path) -> str:
    return str(page.relative_to(ROOT))


def blocks(page: Path, language: str | None = None) -> list[tuple[str, str, int]]:
    """(language, code, line of the fence) of each fenced block, in order."""
    text = page.read_text()
    found = [
        (m.group(1), m.group(2), text.count("\n", 0, m.start()) + 1) for m in FENCE.finditer(text)
    ]
    return [b for b in found if language is None or b[0] == language]


def pages_with(language: str) -> list:
    return [pytest.param(p, id=name(p)) for p in PAGES if blocks(p, language)]


@pytest.mark.parametrize("page", [pytest.param(p, id=name(p)) for p in PAGES])
def test_every_block_is_fenced_at_the_margin_with_a_language_the_tests_know(page):
    text = page.read_text()
    assert not re.findall(r"^[ \t]+```", text, re.M), f"{name(page)}: an indented fence"
    assert len(re.findall(r"^```", text, re.M)) % 2 == 0, f"{name(page)}: an unclosed fence"
    for language, _, line in blocks(page):
        assert language in LANGUAGES, f"{name(page)}:{line}: ```{language} (use one of {LANGUAGES})"


# -- python: every block runs, one scope per page ----------------------------------------------


def check_mat_example(scope: dict, out: str) -> None:
    stats = scope["stats"]
    assert stats.passes == 3  # steps=3: the clean pass and two perturbed
    assert set(stats.delta_norm) == {"txt", "act"}
    assert len(stats.losses) == 3 and stats.clean_loss == stats.losses[0]
    assert 0 < stats.delta_norm["act"] <= 0.5 + 1e-6  # each site inside its own eps
    assert 0 < stats.delta_norm["txt"] <= 1.0 + 1e-6


def check_mat_guide(scope: dict, out: str) -> None:
    check_mat_example(scope, out)
    seen = scope["seen"]  # the closure's view of the delta, pass by pass
    assert len(seen) == 3 and seen[0] == 0.0 and all(0 < n <= 1.0 + 1e-6 for n in seen[1:])


def check_methods_guide(scope: dict, out: str) -> None:
    lines = out.splitlines()
    assert "'freelb'" in lines[0] and "'neftune'" in lines[0]
    rows = {line.split()[0]: line.split()[1:] for line in lines[1:5]}
    passes = {method: int(row[0]) for method, row in rows.items()}
    assert passes == {"freelb": 3, "smart": 3, "r3f": 2, "neftune": 1}  # the table's passes
    for method, row in rows.items():  # the budget, realised (FreeLB's ball: at most)
        assert 0 < float(row[1]) <= 0.05 * 1.05 and (method == "freelb" or float(row[1]) > 0.047)
    import torch

    result = scope["result"]
    with torch.no_grad():
        clean = (scope["model"](scope["tokens"]).argmax(-1) == scope["labels"]).float().mean()
    assert result.accuracy[0] == float(clean)  # radius 0 is the clean accuracy
    assert list(result.accuracy) == sorted(result.accuracy, reverse=True)


def check_encoders_guide(scope: dict, out: str) -> None:
    import torch

    enc = scope["CharCodes"](dim=4)
    feats = enc.encode(["ab", "abc"])
    assert feats.tokens.shape == (2, 3, 4)
    assert feats.mask.tolist() == [[True, True, False], [True, True, True]]
    by_hand = (enc.table.weight[ord("a")] + enc.table.weight[ord("b")]) / 2  # padding left out
    assert torch.allclose(feats.pooled[0], by_hand)


def check_policies_guide(scope: dict, out: str) -> None:
    import policies

    config = scope["config"]
    assert config.mat.sites == ("img",) and config.mat.img.eps == 1.0
    assert config.mat.txt.eps == policies.PolicyConfig().mat.txt.eps  # the others untouched
    assert "dialmat-mat-image-big" not in [v.name for v in policies.variant_infos()]


def check_config_guide(scope: dict, out: str) -> None:
    config = scope["config"]
    assert (config.seed, config.train.epochs, config.train.seed) == (1, 4, 1)


def check_huggingface_guide(scope: dict, out: str) -> None:
    trainer = scope["trainer"]
    assert trainer.state.global_step == scope["args"].max_steps  # it trained, through our steps
    assert math.isfinite(trainer.state.log_history[-1]["train_loss"])
    assert trainer.sites["input_embeddings"].method == "freelb"
    # TRL: each logged window counts its tokens once (8 sequences of 4 to 8 tokens a step)
    sft, logs = scope["sft"], scope["sft_logs"]
    assert sft.state.global_step == 4 and len(logs) == 2
    assert sft.perturbation.module is sft.model.get_input_embeddings()
    assert 2 * 8 * 4 <= logs[0]["num_tokens"] <= 2 * 8 * 8
    # PEFT: the site is the frozen base embeddings, and the adapter alone moved
    lora = scope["lora_model"]
    base_embeddings = lora.get_base_model().get_input_embeddings()
    assert scope["lora_trainer"].perturbation.module is base_embeddings
    trainable = {n for n, p in lora.named_parameters() if p.requires_grad}
    assert scope["moved"] == trainable and len(trainable) == 8
    assert all("lora_" in n for n in trainable)
    # packing: the rows were packed, and each sequence's noise sits under its own bound
    assert scope["packed"].state.global_step == 4
    assert all(0.5 < peak <= 1.0 + 1e-6 for peak in scope["peaks"])
    # Lightning and accelerate: every step ran, and the tiny BERTs learned the first token
    losses = scope["module"].clean_losses
    assert scope["lightning_trainer"].global_step == len(losses) == 16 and losses[-1] < losses[0]
    assert scope["updates"] == 16 and len(scope["accelerate_losses"]) == 32
    assert scope["accelerate_losses"][-1] < scope["accelerate_losses"][0]


CHECKS = {
    "README.md": check_mat_example,
    "docs/guides/mat.md": check_mat_guide,
    "docs/guides/methods.md": check_methods_guide,
    "docs/guides/encoders.md": check_encoders_guide,
    "docs/guides/policies.md": check_policies_guide,
    "docs/guides/config.md": check_config_guide,
    "docs/guides/huggingface.md": check_huggingface_guide,
}


@pytest.mark.parametrize("page", pages_with("python"))
def test_the_python_blocks_of_a_page_run(page, tmp_path, monkeypatch, capsys):
    import encoders

    monkeypatch.chdir(tmp_path)  # whatever a block writes lands here
    before = set(encoders.plugin_manager().list_name_plugin())
    scope: dict = {"__name__": "__docs__"}
    for _, code, line in blocks(page, "python"):
        exec(compile("\n" * line + code, name(page), "exec"), scope)  # tracebacks: page lines
    out = capsys.readouterr().out
    added = set(encoders.plugin_manager().list_name_plugin()) - before
    left = [n for n, plugin in added if not isinstance(plugin, types.ModuleType)]  # not built-ins
    assert not left, f"{name(page)} leaves plugins registered: {left}"
    CHECKS.get(name(page), lambda scope, out: None)(scope, out)


def test_every_page_with_a_check_has_python_blocks():
    assert {name(p.values[0]) for p in pages_with("python")} >= set(CHECKS)


# -- bash: commands parse and name what exists -------------------------------------------------


def commands(code: str) -> list[list[str]]:
    """Each command of a bash block as a shell splits it (continuations joined, comments off)."""
    found = []
    for line in code.replace("\\\n", " ").splitlines():
        tokens = shlex.split(line, comments=True)
        while tokens:
            cut = next((i for i, t in enumerate(tokens) if t in ("&&", ";", "|", "||")), None)
            found.append(tokens[:cut])
            tokens = [] if cut is None else tokens[cut + 1 :]
    return [c for c in found if c]


def make_targets() -> set[str]:
    text = (ROOT / "Makefile").read_text()
    return set(re.findall(r"^([a-z][\w-]*):", text, re.M))


def check_dialmat(argv: list[str], where: str) -> None:
    """Parsed by the real parser; every name it gives is registered; overrides resolve."""
    from benchmarks.cli import build_parser
    from benchmarks.cli.common import names, run_overrides
    from benchmarks.config import PRESETS, preset_info, resolve
    from benchmarks.kinds import get_kind
    from benchmarks.tasks import SPLITS, create_task, task_infos
    from benchmarks.tasks.wording import SPLITS as WORDING_SPLITS
    from policies.variants import VARIANTS

    try:
        args = build_parser().parse_args(argv)
    except SystemExit:
        pytest.fail(f"{where}: `dialmat {shlex.join(argv)}` does not parse")
    preset = getattr(args, "preset", None)
    kind = get_kind(preset_info(preset).kind) if preset in PRESETS.names() else None
    variants = set(VARIANTS.names())
    if kind is not None and kind.name != "embodied":
        variants = {row["name"] for row in kind.arm_rows(preset_info(preset).variants)}
    task = getattr(args, "task", None)
    if task is not None:
        assert task in {t.name for t in task_infos()}, f"{where}: no task {task!r}"
    if args.command == "data":
        presets = create_task(args.task).presets
        assert preset in presets, f"{where}: task {args.task!r} has no data preset {preset!r}"
    elif preset is not None:
        assert preset in PRESETS.names(), f"{where}: no preset {preset!r}"
    for option in ("variant", "variants", "compare_to"):
        value = getattr(args, option, None)
        listed = names(value) if value and value != "all" else []
        unknown = set(listed) - variants
        assert not unknown, f"{where}: --{option.replace('_', '-')} names no variant {unknown}"
    split = getattr(args, "split", None)
    if split:  # "" is the kind's default
        valid = SPLITS if kind is None or kind.name == "embodied" else WORDING_SPLITS
        assert split in valid, f"{where}: no split {split!r}"
    if args.command in ("train", "ablate"):  # every --set reaches a field, for every arm
        if args.command == "train":
            arms = [args.variant]
        elif args.variants and args.variants != "all":
            arms = names(args.variants)
        else:
            arms = list(preset_info(args.preset).variants)
        for arm in arms:
            (kind.resolve if kind else resolve)(args.preset, arm, 0, run_overrides(args))


@pytest.mark.parametrize("page", pages_with("bash"))
def test_the_bash_blocks_of_a_page_name_real_commands(page):
    targets = make_targets()
    for _, code, line in blocks(page, "bash"):
        where = f"{name(page)}:{line}"
        for command in commands(code):
            while re.match(r"^[A-Z_]+=", command[0]):  # NAME=text bash ...: the environment's
                command = command[1:]
            program = Path(command[0]).name  # .venv/bin/dialmat is dialmat
            if program == "dialmat":
                check_dialmat(command[1:], where)
            elif "-m" in command and command[command.index("-m") + 1] == "benchmarks":
                check_dialmat(command[command.index("-m") + 2 :], where)  # torchrun, python
            elif program == "make":
                unknown = {t for t in command[1:] if "=" not in t} - targets
                assert not unknown, f"{where}: no Makefile target {unknown}"
            elif program in ("mlflow", "tensorboard"):  # the track extra's
                check_flags(command, where)
            elif program == "bash":  # one of the repository's scripts: there, and it parses
                script = ROOT / command[1]
                assert script.is_file(), f"{where}: no script {command[1]}"
                proc = subprocess.run(["bash", "-n", str(script)], capture_output=True, text=True)
                assert proc.returncode == 0, f"{where}: {proc.stderr}"
            else:
                assert program in ("pip", "git", "cd"), f"{where}: what runs {command[0]!r}?"


def check_flags(command: list[str], where: str) -> None:
    """Each --flag of `command` (`mlflow ui ...`, `tensorboard ...`) is one that the program's
    own --help names, from the venv (the track extra, which `make test` installs)."""
    program = str(Path(sys.executable).parent / command[0])
    words = command[:2] if command[0] == "mlflow" else command[:1]  # mlflow's subcommand
    proc = subprocess.run([program, *words[1:], "--help"], capture_output=True, text=True)
    assert proc.returncode == 0, f"{where}: {shlex.join(words)} --help: {proc.stderr[-300:]}"
    for flag in (c.split("=")[0] for c in command if c.startswith("--")):
        assert flag in proc.stdout, f"{where}: {shlex.join(words)} has no {flag}"


@pytest.mark.parametrize("page", pages_with("sh"))
def test_the_scripts_of_a_page_parse_and_their_dialmat_commands_are_real(page):
    """An sh block is a script (an sbatch file): bash parses it, and each dialmat command in
    it is checked as a bash block's are."""
    for _, code, line in blocks(page, "sh"):
        where = f"{name(page)}:{line}"
        proc = subprocess.run(["bash", "-n"], input=code, capture_output=True, text=True)
        assert proc.returncode == 0, f"{where}: {proc.stderr}"
        found = [c for c in commands(code) if Path(c[0]).name == "dialmat"]
        assert found, f"{where}: a script without a dialmat command"
        for command in found:
            check_dialmat(command[1:], where)


def test_the_makefile_has_the_targets_the_readme_promises():
    assert {"demo", "test", "test-fast", "docs"} <= make_targets()
    text = README.read_text()
    for target in ("make demo", "make test", "make test-fast", "make docs"):
        assert target in text


@pytest.mark.parametrize("page", pages_with("toml"))
def test_the_toml_blocks_of_a_page_parse(page):
    tomllib = pytest.importorskip("tomllib")
    for _, code, _ in blocks(page, "toml"):
        tomllib.loads(code)


# -- the README: short, its links resolve, its headline numbers are the results pages' ---------


def test_the_readme_is_the_front_door():
    lines = README.read_text().count("\n")
    assert lines <= 250, f"README.md has {lines} lines: move the detail to docs/"
    quick_start = README.read_text().split("## Quick start", 1)[1].split("\n## ", 1)[0]
    bash = [b for b in FENCE.finditer(quick_start) if b.group(1) == "bash"]
    assert [c[:2] for c in commands(bash[0].group(2))] == [["make", "demo"], ["make", "test"]]


def slug(heading: str) -> str:
    """The anchor Python-Markdown's toc gives a heading."""
    text = re.sub(r"[^\w\s-]", "", heading.strip().lower())
    return re.sub(r"[\s]+", "-", text)


def resolves(target: str, base: Path) -> None:
    """A relative link's file exists from `base`, and its anchor is one of the file's headings."""
    if re.match(r"[a-z]+:", target):
        return
    path, _, anchor = target.partition("#")
    file = base / path
    assert file.exists(), target
    if anchor:
        headings = re.findall(r"^#+ (.*)$", file.read_text(), re.M)
        assert anchor in {slug(h) for h in headings}, target


def test_the_readmes_links_resolve():
    for target in re.findall(r"\]\(([^)\s]+)\)", README.read_text()):
        resolves(target, ROOT)


def test_the_changelogs_links_resolve_on_github_and_on_the_site():
    """Each label is defined twice: a repository's Markdown (CommonMark) takes the first
    definition, read from the root; the site's (Python-Markdown, through docs/changelog.md's
    include) the last, read from docs/. The strict site build checks the last; this, both."""
    definitions: dict[str, list[str]] = {}
    for label, target in re.findall(r"^\[([\w-]+)\]: (\S+)$", CHANGELOG.read_text(), re.M):
        definitions.setdefault(label, []).append(target)
    used = set(re.findall(r"\]\[([\w-]+)\]", CHANGELOG.read_text()))
    assert used and used <= set(definitions), sorted(used - set(definitions))
    for label, targets in definitions.items():
        assert len(targets) == 2, (label, targets)
        resolves(targets[0], ROOT)
        resolves(targets[-1], DOCS)


NUMBER = r"[+-]?\d\.\d{3}"


def headlines() -> list:
    """The README's headline tables: each after a `<!-- headline: PAGE -->` mark."""
    text = README.read_text()
    found = re.findall(r"<!-- headline: (\S+) -->\n(.*?)(?=\n<!-- headline|\n## )", text, re.S)
    return [pytest.param(page, section, id=page) for page, section in found]


def tables(text: str) -> list[list[dict[str, str]]]:
    """Every markdown table of a text, as rows of {header: cell}."""
    out = []
    for block in re.findall(r"(?:^\|.*\|\n?)+", text, re.M):
        lines = [
            [c.strip() for c in line.strip().strip("|").split("|")] for line in block.splitlines()
        ]
        header = lines[0]
        out.append([dict(zip(header, row)) for row in lines[2:]])
    return out


def arms(text: str, metric: str = "SR") -> dict[str, list[str]]:
    """variant name -> the `metric` means of every table row naming it as `(\\`variant\\`)`."""
    return {
        variant: [re.match(NUMBER, row[metric]).group() for row in rows]
        for variant, rows in arm_rows(text, metric).items()
    }


def paired(
    text: str, variant: str, reference: str, metric: str = "SR"
) -> tuple[str, str, str, str] | None:
    """(difference, low, high, MDE) of variant - reference in `metric`, from either direction."""
    for table in tables(text):
        for row in table:
            if row.get("metric") != metric or "difference" not in row:
                continue
            pair = (row.get("variant"), row.get("reference"))
            values = re.findall(NUMBER, row["difference"])
            if pair == (variant, reference):
                return (*values, row["MDE"])
            if pair == (reference, variant):  # b - a = -(a - b), its interval mirrored
                flip = [f"{-float(v):+.3f}" for v in values]
                return (flip[0], flip[2], flip[1], row["MDE"])
    return None


@pytest.mark.parametrize("page, section", headlines())
def test_the_readmes_headline_numbers_are_the_results_pages(page, section):
    """The README's headline tables and paired lines hold the numbers of the committed
    results pages (docs/results/, `dialmat report --page`)."""
    results = ROOT / page
    assert results.exists(), f"the README quotes {page}, which is not committed"
    text = results.read_text()
    rows = tables(section)[0]
    assert rows, section
    metric = list(rows[0])[1]  # the kind's main metric, the first column after the method's
    on_page = arms(text, metric)
    for row in rows:
        variant = re.search(r"\(`([\w-]+)`\)", row["method"]).group(1)
        assert variant in on_page, f"{variant} is not on {page}"
        assert row[metric] in on_page[variant], (variant, row[metric], on_page[variant])
        if "PWSR" in row:
            pwsr = [r["PWSR"].split(" ")[0] for r in arm_rows(text)[variant]]
            assert row["PWSR"] in pwsr, (variant, row["PWSR"], pwsr)
        if "paper SR" in row:  # "-" where the paper has no such row
            from policies import variant_info

            paper = variant_info(variant).paper
            assert row["paper SR"] == ("-" if paper is None else f"{paper[0]:.2f}"), variant
        robust = robust_arms(text, metric).get(variant, {})
        for header, cell in row.items():
            if header.startswith(ROBUST):  # "robust acc. 0.1 r": the page's "0.1 r" column
                radius = header.removeprefix(ROBUST)
                assert robust.get(radius, "").startswith(cell), (variant, header, cell, robust)
    # the bold claim: "**A - B: +0.006 SR [-0.008, +0.020]**", A and B the page's labels
    said = rf"\*\*([^*]+?) - ([^*]+?): ({NUMBER}) {re.escape(metric)} \[({NUMBER}), ({NUMBER})\]"
    claim = re.search(said, section)
    assert claim, section
    claimed, against = claim.group(1, 2)
    found = paired(text, claimed, against, metric)
    assert found is not None and found[:3] == claim.groups()[2:], (found, claim.groups())
    mde = re.search(r"MDE (\d\.\d{3})", section[claim.end() :])
    if mde:
        assert found[3] == mde.group(1)
    for table in tables(section):  # paired differences, a column per pair, in any table
        for row in table:
            variant = re.sub(r" \(`[\w-]+`\)$", "", row["method"])
            for header, cell in row.items():
                if pair := PAIR.match(header):
                    metric, reference = pair.groups()
                    if reference == variant and cell == "-":
                        continue  # an arm against itself: no pair
                    on = page_pair(text, variant, reference, metric.removeprefix(ROBUST))
                    assert cell == on, (variant, header, cell, on)
    said = rf"{re.escape(claimed)} - {re.escape(against)} at (\S+ r): "
    said += rf"({NUMBER}) \[({NUMBER}), ({NUMBER})\]"
    for radius, *numbers in re.findall(said, section):  # in the robust paired table
        cells = [r for t in tables(text) for r in t if r.get("variant") == claimed
                 and r.get("reference") == against and radius in r]  # fmt: skip
        assert cells and re.findall(NUMBER, cells[0][radius]) == numbers, (radius, numbers)


ROBUST = "robust acc. "  # a README column of robust accuracy at a radius
# a README column of paired differences: "SR - w/o MAT", "held-out acc. - plain fine-tuning"
PAIR = re.compile(r"^(SR|PWSR|held-out acc\.|robust acc\. \S+ r) - (.+)$")


def arm_rows(text: str, metric: str = "SR") -> dict[str, list[dict[str, str]]]:
    """variant name -> every row of the page's arms tables (those with a `metric` column)."""
    found: dict[str, list[dict[str, str]]] = {}
    for table in tables(text):
        for row in table:
            variant = re.search(r"\(`([\w-]+)`\)", next(iter(row.values()), ""))
            if variant and metric in row:
                found.setdefault(variant.group(1), []).append(row)
    return found


def page_pair(text: str, variant: str, reference: str, metric: str) -> str | None:
    """A README cell of variant - reference, "difference [low, high], MDE m", as the page's
    paired tables print it: `metric` SR or PWSR from the paired table, a radius ("0.1 r") from
    the robust one (whose MDE is the largest of its row)."""
    for table in tables(text):
        for row in table:
            if (row.get("variant"), row.get("reference")) != (variant, reference):
                continue
            if row.get("metric") == metric or ("metric" not in row and metric in row):
                cell = row["difference"] if "metric" in row else row[metric]
                return f"{cell}, MDE {row['MDE']}"
    return None


def robust_arms(text: str, metric: str = "SR") -> dict[str, dict[str, str]]:
    """variant name -> {radius column ("0.1 r"): cell} of the page's robust accuracy table (the
    one with a clean column and no `metric` one)."""
    found: dict[str, dict[str, str]] = {}
    for table in tables(text):
        for row in table:
            variant = re.search(r"\(`([\w-]+)`\)", next(iter(row.values()), ""))
            if variant and "clean" in row and metric not in row:
                found[variant.group(1)] = row
    return found


@pytest.mark.parametrize(
    "guide, heading, page",
    [
        ("ablation.md", "## The quick ablation", "quick.md"),
        ("ablation.md", "## The decisive test of MAT", "decisive.md"),
        ("text.md", "## The decisive run", "text.md"),
    ],
)
def test_the_guides_numbers_are_on_the_results_page(guide, heading, page):
    """A guide says in words what a results page shows: each result it quotes (a number with
    three decimals; a pair may be quoted the other way round, so the magnitude) is on the
    generated page, so a rerun that moves one fails here until the words are read again."""
    guide = (DOCS / "guides" / guide).read_text()
    section = guide.split(heading, 1)[1].split("\n## ", 1)[0]
    text = (DOCS / "results" / page).read_text()
    on_page = {n.lstrip("+-") for n in re.findall(NUMBER, text)}
    quoted = {n.lstrip("+-") for n in re.findall(NUMBER, section)}
    assert quoted, heading
    assert quoted <= on_page, sorted(quoted - on_page)


def test_every_headline_table_is_checked():
    assert sorted(p.values[0] for p in headlines()) == [
        "docs/results/decisive.md",
        "docs/results/quick.md",
        "docs/results/text.md",
    ]


# -- the design page's layout, the API reference, the doctest extension ------------------------


def packages() -> set[str]:
    """Every package folder (a folder with an __init__.py), found without walking .venv."""
    tops = [d for d in ROOT.iterdir() if d.is_dir() and (d / "__init__.py").is_file()]
    return {str(p.parent.relative_to(ROOT)) + "/" for top in tops for p in top.rglob("__init__.py")}


def test_the_layout_names_every_package_and_only_what_exists():
    """Every path the design page's Layout names exists, and every package folder is named."""
    section = (DOCS / "guides" / "design.md").read_text().split("## Layout", 1)[1]
    block = FENCE.search(section).group(2)
    named = set(re.findall(r"^([a-z_/]+/)", block, re.M))
    for folder in named:
        assert (ROOT / folder).is_dir(), folder
    assert packages() <= named, packages() - named
    files = set(re.findall(r"\b([a-z_]+\.py)\b", block))
    here = {p.name for folder in named for p in (ROOT / folder).glob("*.py")}
    assert files <= here, files - here


API = {
    "mat": "mat",
    "encoders": "encoders",
    "policies": "policies",
    "benchmarks.tasks": "benchmarks",
}


@pytest.mark.parametrize("package", sorted(API))
def test_the_api_reference_shows_every_export(package):
    """Each package's `__all__` is on its API page, as `::: package.Name` or in a members list
    under `::: package`."""
    module = importlib.import_module(package)
    text = (DOCS / "api" / f"{API[package]}.md").read_text()
    shown = set(re.findall(rf"^::: {re.escape(package)}\.(\w+)$", text, re.M))
    whole = re.search(rf"^::: {re.escape(package)}\n((?:    .*\n)+)", text, re.M)
    if whole and "members:" in whole.group(1):
        shown |= set(re.findall(r"^        - (\w+)$", whole.group(1), re.M))
    folder = ROOT / package.replace(".", "/")
    shown = {n for n in shown if not (folder / f"{n}.py").exists() or n in module.__all__}
    assert shown == set(module.__all__), (set(module.__all__) - shown, shown - set(module.__all__))


API_PAGES = [p for p in sorted((DOCS / "api").glob("*.md")) if "\n::: " in p.read_text()]


def test_the_api_pages_are_found():
    assert {p.stem for p in API_PAGES} == set(API.values()) | {"benchmarks"}


@pytest.mark.parametrize("page", API_PAGES, ids=name)
def test_every_name_an_api_page_shows_exists(page):
    """mkdocstrings skips a `members:` entry that names nothing, silently: a renamed function
    would vanish from the reference. Every `::: module` exists, and so does each member listed
    under it."""
    found = re.findall(r"^::: ([\w.]+)\n((?:    .*\n)*)", page.read_text(), re.M)
    for target, options in found:
        parts = target.split(".")
        for cut in range(len(parts), 0, -1):  # the longest importable prefix, then attributes
            try:
                obj = importlib.import_module(".".join(parts[:cut]))
                break
            except ModuleNotFoundError:
                continue
        for attr in parts[cut:]:
            assert hasattr(obj, attr), f"{page.name}: {target} does not exist"
            obj = getattr(obj, attr)
        for member in re.findall(r"^        - (\w+)$", options, re.M):
            assert hasattr(obj, member), f"{page.name}: {target}.{member} does not exist"


def test_doctests_in_docstrings_are_fenced_as_pycon_for_the_site():
    pytest.importorskip("griffe")
    path = DOCS / "_ext" / "doctest_blocks.py"  # loaded by path, as mkdocstrings loads it
    spec = importlib.util.spec_from_file_location("doctest_blocks", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    text = "Adds one:\n>>> 1 + 1\n2\n\nThen more.\n\n```python\n>>> kept\n```\n    >>> x\n    ... y"
    assert module.fence_doctests(text) == (
        "Adds one:\n\n```pycon\n>>> 1 + 1\n2\n```\n\nThen more.\n\n```python\n>>> kept\n```\n\n"
        "    ```pycon\n    >>> x\n    ... y\n    ```"
    )
    assert module.fence_doctests(module.fence_doctests(text)) == module.fence_doctests(text)
