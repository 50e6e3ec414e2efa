"""The plugin system: in-process plugins, real entry-point discovery, and the errors."""

import importlib.util
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import clirun
import pytest
import torch
import torch.nn.functional as F

import encoders
import encoders.perturbations  # plugins' methods into mat's registry, as a user connects them
import mat

DIST = Path(__file__).parent / "plugin_dist"


class Doubler(encoders.Encoder):
    modality, embed_dim = "text", 2

    def __init__(self):
        super().__init__("doubler", {}, "random")

    def encode(self, batch):
        pooled = torch.tensor([[float(len(s)), 2.0 * len(s)] for s in batch])
        return encoders.Features(
            pooled=pooled, tokens=pooled[:, None], mask=torch.ones(len(batch), 1, dtype=torch.bool)
        )


class DoublerPlugin:
    @encoders.hookimpl
    def register_encoders(self, register):
        register(
            "doubler", lambda pretrained=False: Doubler(), modality="text", description="len x 2"
        )


def test_a_plugin_registered_in_process_lists_and_builds(register_plugin):
    assert "doubler" not in encoders.list_encoders()
    register_plugin(DoublerPlugin(), "doubler-plugin")
    assert "doubler" in encoders.list_encoders("d*")
    info = encoders.encoder_info("doubler")
    assert (info.plugin, info.modality, info.description) == ("doubler-plugin", "text", "len x 2")
    out = encoders.create_encoder("doubler").encode(["abc"])
    assert out.pooled.tolist() == [[3.0, 6.0]]


def test_after_the_fixture_the_plugin_is_gone():
    assert "doubler" not in encoders.list_encoders()


def test_a_duplicate_name_names_both_plugins(register_plugin):
    class Clash:
        @encoders.hookimpl
        def register_encoders(self, register):
            register("tiny-resnet", lambda pretrained=False: None, modality="image")

    register_plugin(Clash(), "clash")
    # The third party yields (built-ins register first) and every other name still works.
    with pytest.warns(UserWarning, match="'tiny-resnet' is registered twice") as caught:
        names = encoders.list_encoders()
    message = str(caught[0].message)
    assert "'encoders.resnet'" in message and "'clash'" in message and "(skipped)" in message
    assert encoders.encoder_info("tiny-resnet").plugin == "encoders.resnet"
    assert "tiny-clip-text" in names and any("'clash'" in e for e in encoders.plugin_errors())


def test_a_clash_of_a_plugin_the_user_asked_for_is_an_error(register_plugin, monkeypatch):
    class Clash:
        @encoders.hookimpl
        def register_encoders(self, register):
            register("tiny-resnet", lambda pretrained=False: None, modality="image")

    register_plugin(Clash(), "clash")
    monkeypatch.setenv("DIALMAT_LOAD_PLUGINS", "clash")  # "load this one": it must work
    with pytest.raises(encoders.EncoderRegistrationError, match="'tiny-resnet' is registered tw"):
        encoders.list_encoders()


def test_a_plugin_that_raises_is_reported_and_the_others_still_list(register_plugin):
    class Raises:
        @encoders.hookimpl
        def register_encoders(self, register):
            raise RuntimeError("no GPU here")

    register_plugin(Raises(), "raises")
    with pytest.warns(UserWarning, match="'raises' failed in register_encoders: RuntimeError"):
        names = encoders.list_encoders()
    assert "tiny-clip-text" in names
    assert any("'raises'" in e for e in encoders.plugin_errors())


def test_unknown_name_offers_close_matches_and_all_names():
    with pytest.raises(encoders.UnknownEncoderError) as err:
        encoders.create_encoder("tiny-reznet")
    message = str(err.value)
    assert "Unknown encoder 'tiny-reznet'. Did you mean: tiny-resnet" in message
    assert "Available: clip-image, clip-text, deberta" in message


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """The example distribution, really installed (into a temporary target) by pip."""
    target = tmp_path_factory.mktemp("site")
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "install",
            "--quiet",
            "--no-deps",
            "--no-build-isolation",
            "--target",
            str(target),
            str(DIST),
        ],
        check=True,
        capture_output=True,
        timeout=clirun.HANG_S,
    )
    return target


def list_in_subprocess(site, **env):
    code = (
        "import json, warnings, encoders\n"
        "warnings.simplefilter('ignore')\n"
        "names = encoders.list_encoders()\n"
        "info = encoders.encoder_info('demo-bow') if 'demo-bow' in names else None\n"
        "print(json.dumps({'names': names, 'errors': encoders.plugin_errors(),"
        " 'dist': info and info.distribution,"
        " 'shape': info and list("
        "encoders.create_encoder('demo-bow').encode(['a b c']).tokens.shape)}))"
    )
    environ = {k: v for k, v in os.environ.items() if not k.startswith("DIALMAT_")}
    environ.update(PYTHONPATH=str(site), **env)
    proc = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        env=environ,
        timeout=clirun.HANG_S,
    )
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


@pytest.mark.slow  # pip-installs a distribution, or runs its own process
def test_entry_point_plugins_are_discovered_and_a_broken_one_is_reported(installed):
    got = list_in_subprocess(installed)
    assert "demo-bow" in got["names"] and "tiny-resnet" in got["names"]
    assert got["dist"] == "dialmat-demo-plugin"
    assert got["shape"] == [1, 3, 8]
    assert any(
        "'broken' from distribution 'dialmat-demo-plugin'" in e and "broken on purpose" in e
        for e in got["errors"]
    ), got["errors"]


@pytest.mark.slow  # pip-installs a distribution, or runs its own process
def test_environment_switches_restrict_autoload(installed):
    off = list_in_subprocess(installed, DIALMAT_DISABLE_PLUGIN_AUTOLOAD="1")
    assert "demo-bow" not in off["names"] and "tiny-resnet" in off["names"] and not off["errors"]
    only = list_in_subprocess(installed, DIALMAT_LOAD_PLUGINS="demo")
    assert "demo-bow" in only["names"] and not only["errors"]  # 'broken' was not even imported


def test_a_registration_keyword_the_registry_does_not_take_is_named(register_plugin):
    class Typo:
        @encoders.hookimpl
        def register_encoders(self, register):
            register("typo", lambda pretrained=False: None, modality="text", modalty="text")

    register_plugin(Typo(), "typo-plugin")
    with pytest.warns(UserWarning, match="unknown keyword modalty; valid"):
        assert "typo" not in encoders.list_encoders()


def test_an_encoder_without_a_modality_is_refused(register_plugin):
    class NoModality:
        @encoders.hookimpl
        def register_encoders(self, register):
            register("nomod", lambda pretrained=False: None)

    register_plugin(NoModality(), "nomod-plugin")
    with pytest.warns(UserWarning, match="'nomod' wrongly: modality None"):
        assert "nomod" not in encoders.list_encoders()


def guide_plugin_files() -> dict[str, str]:
    """The plugin example of the encoders guide: each block after a `<!-- plugin-example: FILE
    -->` mark."""
    text = (Path(__file__).resolve().parents[1] / "docs/guides/encoders.md").read_text()
    found = re.findall(r"<!-- plugin-example: (\S+) -->\n```\w+\n(.*?)```", text, re.S)
    return dict(found)


@pytest.mark.slow  # pip-installs a distribution, or runs its own process
def test_the_guides_plugin_example_installs_lists_and_encodes(tmp_path):
    """The example as a user takes it: its two files written as they stand in the guide, the
    distribution pip-installed (into a target on PYTHONPATH), then `dialmat encoders` and
    `create_encoder` in a fresh process."""
    files = guide_plugin_files()
    assert sorted(files) == ["my_encoders.py", "pyproject.toml"]
    dist = tmp_path / "my-encoders"
    dist.mkdir()
    for name, text in files.items():
        (dist / name).write_text(text)
    site = tmp_path / "site"
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation",
         "--target", str(site), str(dist)],
        check=True, capture_output=True, timeout=clirun.HANG_S,
    )  # fmt: skip
    environ = {k: v for k, v in os.environ.items() if not k.startswith("DIALMAT_")}
    environ["PYTHONPATH"] = str(site)
    listed = subprocess.run(
        clirun.command("encoders", "char-*"),
        capture_output=True, text=True, env=environ, timeout=clirun.HANG_S,
    )  # fmt: skip
    assert listed.returncode == 0, listed.stderr
    assert "char-codes" in listed.stdout and "character codes, embedded" in listed.stdout
    code = (
        "import json, encoders, torch\n"
        "enc = encoders.create_encoder('char-codes', dim=4)\n"
        "f = enc.encode(['ab', 'abc'])\n"
        "again = encoders.create_encoder('char-codes', dim=4)\n"
        "print(json.dumps({'shape': list(f.tokens.shape), 'mask': f.mask.tolist(),"
        " 'pooled': f.pooled[0].tolist(), 'a': enc.table.weight[97].tolist(),"
        " 'b': enc.table.weight[98].tolist(), 'same': enc.fingerprint == again.fingerprint,"
        " 'dist': encoders.encoder_info('char-codes').distribution}))"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        env=environ,
        timeout=clirun.HANG_S,
    )
    assert proc.returncode == 0, proc.stderr
    got = json.loads(proc.stdout)
    assert got["shape"] == [2, 3, 4] and got["mask"] == [[True, True, False], [True] * 3]
    # the pooled vector of "ab" is the mean of the rows of 'a' (97) and 'b' (98), by hand
    assert got["pooled"] == pytest.approx([(x + y) / 2 for x, y in zip(got["a"], got["b"])])
    assert got["same"] and got["dist"] == "my-encoders"


def test_a_factory_without_pretrained_builds_random_and_refuses_weights(register_plugin):
    class Plain:
        @encoders.hookimpl
        def register_encoders(self, register):
            register("plain", lambda dim=2: Doubler(), modality="text")

    register_plugin(Plain(), "plain-plugin")
    assert encoders.create_encoder("plain").encode(["ab"]).pooled.tolist() == [[2.0, 4.0]]
    with pytest.raises(encoders.EncoderOptionError, match="loads no pretrained weights"):
        encoders.create_encoder("plain", pretrained="weights.pt")
    with pytest.raises(encoders.EncoderOptionError, match="its options: dim"):
        encoders.create_encoder("plain", width=3)


# -- perturbation methods from plugins --------------------------------------------------------


class HalfStep(mat.PGD):
    method = "half-step"


class PerturbationPlugin:
    @encoders.hookimpl
    def register_perturbations(self, register):
        register("half-step", HalfStep, description="PGD under another name")


def test_a_plugin_perturbation_is_created_by_name_through_mat(register_plugin):
    assert "half-step" not in mat.list_perturbations()
    register_plugin(PerturbationPlugin(), "half-plugin")
    assert "half-step" in mat.list_perturbations()
    pert = mat.create_perturbation("half-step", torch.nn.Embedding(5, 4), eps=0.2, site="tok")
    assert isinstance(pert, HalfStep) and pert.config.eps == 0.2 and pert.name == "tok"
    assert mat.get_method("half-step").source == "half-plugin"


def test_a_plugin_taking_a_built_in_name_is_refused_by_name(register_plugin):
    class Squatter:
        @encoders.hookimpl
        def register_perturbations(self, register):
            register("freelb", HalfStep)

    register_plugin(Squatter(), "squatter")
    with pytest.warns(UserWarning, match="'squatter'.*'freelb' is a built-in"):
        names = mat.list_perturbations()
    assert "freelb" in names and mat.get_method("freelb").source == "mat"  # the built-in's


def test_a_perturbation_class_that_cannot_be_built_is_refused_at_registration(register_plugin):
    class NoStep(mat.Perturbation):  # forgot _step: Python cannot instantiate it
        pass

    class Plugin:
        @encoders.hookimpl
        def register_perturbations(self, register):
            register("no-step", NoStep)

    register_plugin(Plugin(), "no-step-plugin")
    with pytest.warns(UserWarning, match="'no-step' wrongly: .*NoStep does not implement _step"):
        assert "no-step" not in mat.list_perturbations()


def test_a_broken_perturbation_plugin_is_reported_and_the_others_load(register_plugin):
    class Broken:
        @encoders.hookimpl
        def register_perturbations(self, register):
            raise RuntimeError("no luck")

    register_plugin(PerturbationPlugin(), "half-plugin")
    register_plugin(Broken(), "broken-perturbations")
    with pytest.warns(UserWarning, match="'broken-perturbations' failed in register_pert"):
        names = mat.list_perturbations()
    assert "half-step" in names and "moment" in names
    assert any("no luck" in e for e in encoders.plugin_errors())


@pytest.mark.slow  # pip-installs a distribution, or runs its own process
def test_an_entry_point_perturbation_is_discovered_and_trains(installed):
    code = (
        "import json, warnings, torch, encoders.perturbations, mat\n"
        "warnings.simplefilter('ignore')\n"
        "emb = torch.nn.Embedding(5, 4)\n"
        "pert = mat.create_perturbation('demo-sign', emb, step=0.25)\n"
        "with pert.armed():\n"
        "    emb(torch.tensor([[1, 2]])).sum().backward()\n"
        "pert.update()\n"
        "print(json.dumps({'names': mat.list_perturbations(),"
        " 'source': mat.get_method('demo-sign').source,"
        " 'delta': pert.delta.abs().unique().tolist()}))"
    )
    environ = {k: v for k, v in os.environ.items() if not k.startswith("DIALMAT_")}
    environ.update(PYTHONPATH=str(installed))
    proc = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        env=environ,
        timeout=clirun.HANG_S,
    )
    assert proc.returncode == 0, proc.stderr
    got = json.loads(proc.stdout)
    assert "demo-sign" in got["names"] and "smart" in got["names"]
    assert got["source"] == "demo" and got["delta"] == [0.25]


# -- a plugin method with a schedule of its own (VAT) -----------------------------------------


def load_vat():
    """The example distribution's VAT module, imported from its file (as the plugin's own)."""
    spec = importlib.util.spec_from_file_location("dialmat_demo_vat", DIST / "dialmat_demo_vat.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_a_plugin_schedule_runs_through_adversarial_trainer_as_vat_defines_it(register_plugin):
    vat = load_vat()
    register_plugin(vat, "vat-plugin")
    torch.manual_seed(0)
    emb, head = torch.nn.Embedding(20, 6), torch.nn.Linear(6 * 4, 3)
    x, labels = torch.randint(0, 20, (5, 4)), torch.tensor([0, 1, 2, 0, 1])

    def logits_of(h):
        return head(h.flatten(1))

    def closure():
        logits = logits_of(emb(x))
        return F.cross_entropy(logits, labels), logits

    pert = mat.create_perturbation("demo-vat", emb, eps=0.3, xi=0.05, weight=2.0, seed=5)
    trainer = mat.AdversarialTrainer({"tok": pert})
    assert trainer.schedule.name == "vat" and trainer.needs_logits
    stats = trainer.step(closure)
    got = [p.grad.clone() for p in (*emb.parameters(), *head.parameters())]
    assert stats.passes == 3 and stats.kl is not None  # clean, one power iteration, final

    # By hand: d0 = xi * unit(N(0, 1)) from the site's seed (xi large enough for float32); one
    # gradient of the summed KL(p_clean || p(h + d0)); delta = eps * unit(that gradient).
    h = emb(x).detach()
    log_clean = F.log_softmax(logits_of(h), -1).detach()
    noise = torch.randn((5, 4, 6), generator=torch.Generator().manual_seed(5))
    d0 = (0.05 * noise / noise.flatten(1).norm(dim=1)[:, None, None]).requires_grad_()
    log_p = F.log_softmax(logits_of(h + d0), -1)
    (g,) = torch.autograd.grad((log_clean.exp() * (log_clean - log_p)).sum(), d0)
    delta = 0.3 * g / g.flatten(1).norm(dim=1)[:, None, None]
    torch.testing.assert_close(pert.delta, delta, rtol=1e-4, atol=1e-6)
    assert stats.delta_norm["tok"] == pytest.approx(0.3, rel=1e-5)

    for p in (*emb.parameters(), *head.parameters()):
        p.grad = None
    clean_logits = logits_of(emb(x))
    log_q = F.log_softmax(logits_of(emb(x) + delta), -1)
    p_clean = F.softmax(clean_logits, -1).detach()
    kl = (p_clean * (p_clean.log() - log_q)).sum() / 5
    (F.cross_entropy(clean_logits, labels) + 2.0 * kl).backward()
    want = [p.grad for p in (*emb.parameters(), *head.parameters())]
    for a, b in zip(got, want):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)
    with pytest.raises(ValueError, match="steps not an option of the 'vat' schedule"):
        mat.AdversarialTrainer({"tok": pert}, steps=3)


def run_installed(installed, code, timeout=clirun.HANG_S):
    environ = {k: v for k, v in os.environ.items() if not k.startswith("DIALMAT_")}
    environ.update(PYTHONPATH=str(installed))
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=environ, timeout=timeout
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.mark.slow  # pip-installs a distribution, or runs its own process
def test_an_installed_plugin_schedule_trains_the_dialmat_policy(installed, tiny_dataset, tmp_path):
    code = (
        "import json, sys, torch\n"
        "from benchmarks.cli import main\n"
        f"rc = main(['train', '--variant', 'dialmat', '--preset', 'tiny', '--data', "
        f"{str(tiny_dataset)!r}, '--out', {str(tmp_path / 'run')!r}, '--no-progress', "
        "'--set', 'policy.mat.method=demo-vat', '--set', 'policy.mat.options.eps=0.05', "
        "'--set', 'train.epochs=1', '--set', 'questioner.rl_episodes=4'])\n"
        f"last = torch.load({str(tmp_path / 'run' / 'performer' / 'last.pt')!r}, "
        "weights_only=False)\n"
        "print(json.dumps({'rc': rc, 'mat': sorted(last.get('mat', {})),"
        " 'eps': [s['config']['eps'] for s in last.get('mat', {}).values()]}))"
    )
    got = run_installed(installed, code)
    assert got["rc"] == 0
    assert got["mat"] == ["act", "ans", "img", "txt"] and set(got["eps"]) == {0.05}


@pytest.mark.slow  # pip-installs a distribution, or runs its own process
def test_an_installed_plugin_schedule_trains_through_the_hf_trainer(installed, tmp_path):
    hint = (
        "import mat\n"
        "try:\n"
        "    mat.create_perturbation('demo-vat', __import__('torch').nn.Linear(2, 2))\n"
        "except KeyError as e:\n"
        "    print(__import__('json').dumps(str(e)))\n"
    )
    message = run_installed(installed, hint)  # mat alone loads no plugins, and says how to
    assert "(dialmat-demo-plugin)" in message and "`import encoders.perturbations` first" in message
    code = f"""
import json, torch, warnings
warnings.simplefilter("ignore")
import encoders.perturbations  # the plugin layer: mat alone reads no entry points
from transformers import BertConfig, BertForSequenceClassification, TrainingArguments
from mat.integrations.transformers import AdversarialHFTrainer
torch.manual_seed(0)
model = BertForSequenceClassification(BertConfig(vocab_size=50, hidden_size=16,
    num_hidden_layers=1, num_attention_heads=2, intermediate_size=16, num_labels=2))
ones = torch.ones(6, dtype=torch.long)
data = [{{"input_ids": torch.randint(1, 50, (6,)), "attention_mask": ones,
          "labels": torch.tensor(i % 2)}} for i in range(8)]
args = TrainingArguments({str(tmp_path)!r}, max_steps=2, per_device_train_batch_size=4,
    report_to=[], use_cpu=True, logging_steps=1, save_strategy="no")
trainer = AdversarialHFTrainer(model=model, args=args, train_dataset=data,
    method="demo-vat", options={{"eps": 0.1}})
trainer.train()
stats = trainer.last_stats
print(json.dumps({{"passes": stats.passes, "kl": stats.kl is not None,
    "norm": stats.delta_norm["input_embeddings"], "schedule": trainer.perturbation.schedule.name}}))
"""
    got = run_installed(installed, code)
    assert got == {"passes": 3, "kl": True, "norm": pytest.approx(0.1, rel=1e-4), "schedule": "vat"}


@pytest.mark.slow  # pip-installs a distribution, and runs an ablation in its own process
def test_a_kind_of_run_from_a_distribution_runs_through_the_shared_runner(installed, tmp_path):
    """A third party's kind of run (tests/plugin_dist/dialmat_demo_kind.py: an MLP of two
    widths, per-point correctness) and its preset, from entry points, run through `dialmat
    ablate` as the built-in kinds do: worker processes, results.json, the paired bootstrap,
    the tables; a rerun trains nothing."""
    environ = {k: v for k, v in os.environ.items() if not k.startswith("DIALMAT_")}
    environ.update(PYTHONPATH=str(installed), DIALMAT_HOME=str(tmp_path / "home"))
    out = tmp_path / "parity"
    argv = [sys.executable, "-m", "benchmarks", "ablate", "--preset", "demo-parity"]
    argv += ["--out", str(out), "--jobs", "2", "--no-progress"]
    proc = subprocess.run(argv, capture_output=True, text=True, env=environ, timeout=clirun.HANG_S)
    assert proc.returncode == 0, proc.stderr
    results = json.loads((out / "results.json").read_text())
    assert results["kind"] == "demo-parity"
    assert [(r["variant"], r["seed"]) for r in results["runs"]] == [
        (arm, seed) for arm in ("narrow", "wide") for seed in range(3)
    ]
    # wide - narrow, point by point within each seed, from the eval files themselves
    per_seed = []
    for seed in range(3):
        wide, narrow = (
            json.loads((out / "runs" / f"{arm}-s{seed}" / "eval" / "test.json").read_text())
            for arm in ("wide", "narrow")
        )
        a, b = (dict(zip(f["units"]["accuracy"]["keys"], f["units"]["accuracy"]["values"]))
                for f in (wide, narrow))  # fmt: skip
        per_seed.append(sum(a[k] - b[k] for k in a) / len(a))
    (row,) = [c for c in results["comparisons"] if c["metric"] == "accuracy"]
    assert (row["variant"], row["reference"]) == ("wide", "narrow")
    assert row["delta"] == pytest.approx(sum(per_seed) / 3) and row["episodes"] == 64
    table = (out / "results.md").read_text()
    assert "| method | seeds | ACCURACY |" in table and "seeds and points" in table
    stamps = {p: p.stat().st_mtime_ns for p in out.glob("runs/*/eval/test.json")}
    again = subprocess.run(argv, capture_output=True, text=True, env=environ, timeout=clirun.HANG_S)
    assert again.returncode == 0, again.stderr
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps  # nothing ran again
    assert json.loads((out / "results.json").read_text())["runs"] == results["runs"]
