"""Tests never touch the network, run one torch thread, and see only the built-in plugins unless a
test adds one."""

import os
import tempfile

_hub = tempfile.mkdtemp(prefix="dialmat-test-hub-")
os.environ.update(
    {
        "HF_HUB_OFFLINE": "1",
        "TRANSFORMERS_OFFLINE": "1",
        "HF_HOME": _hub,  # an empty cache: no test can pass by finding real weights
        "HF_HUB_CACHE": os.path.join(_hub, "hub"),
        "DIALMAT_DISABLE_PLUGIN_AUTOLOAD": "1",
        # One torch thread in this process and every one it starts: the tests' models are tiny,
        # so a second thread only adds overhead, and on a shared machine it waits for a core
        # (a Performer built 8x slower with two). Set before torch is imported, which reads it.
        "OMP_NUM_THREADS": "1",
    }
)

import pytest  # noqa: E402

import encoders  # noqa: E402


@pytest.fixture
def register_plugin():
    """Register plugin objects in-process for one test; unregistered afterwards."""
    pm = encoders.plugin_manager()
    names = []

    def register(plugin, name):
        encoders.load_plugins()
        pm.register(plugin, name=name)
        names.append(name)

    yield register
    for name in names:
        pm.unregister(name=name)
        pm.errors[:] = [e for e in pm.errors if repr(name) not in e]


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """dialgrid's tiny preset, generated once per session (a few seconds)."""
    from benchmarks.tasks import create_task

    root = tmp_path_factory.mktemp("dialgrid-tiny")
    create_task("dialgrid").generate("tiny", root, jobs=1, progress=False)
    return root


@pytest.fixture(scope="session")
def tiny_template_dataset(tmp_path_factory):
    """The tiny preset in the first dialgrid's single templates and plain frames."""
    from benchmarks.tasks.dialgrid.config import preset
    from benchmarks.tasks.dialgrid.generate import generate

    root = tmp_path_factory.mktemp("dialgrid-tiny-template")
    generate(preset("tiny", language="template", looks="plain"), root, jobs=1, progress=False)
    return root


@pytest.fixture
def dialgrid_env():
    from benchmarks.tasks.dialgrid.env import DialGridEnv

    return DialGridEnv()


@pytest.fixture(scope="session")
def tiny_demos(tiny_dataset):
    """(task, train demos, pseudo_valid demos, pseudo_test episodes) of the tiny dataset."""
    from benchmarks.kinds.embodied.data import demos_from_episodes
    from benchmarks.tasks import create_task

    task = create_task("dialgrid")
    train = demos_from_episodes(task.load(tiny_dataset, "train").episodes(), task)
    valid = demos_from_episodes(task.load(tiny_dataset, "pseudo_valid").episodes(), task)
    test = task.load(tiny_dataset, "pseudo_test").episodes()
    return task, train, valid, test


@pytest.fixture
def make_performer(tiny_demos):
    """make_performer(variant, seed=0, **policy overrides) -> (Performer, tables, val tables),
    the policy of the tiny preset."""
    import torch

    from benchmarks.config import resolve
    from benchmarks.kinds.embodied.data import make_spec
    from policies.features import FeatureTables
    from policies.policy import Performer

    task, train, valid, _ = tiny_demos

    def make(variant="dialmat", seed=0, **overrides):
        config = resolve("tiny", variant, seed, {"policy": overrides}).policy
        torch.manual_seed(seed)
        performer = Performer(make_spec(variant, config, task, train))
        tables = FeatureTables(performer.featurizer, train)
        return performer, tables, FeatureTables(performer.featurizer, valid)

    return make


@pytest.fixture
def env(tmp_path, monkeypatch):
    """A DIALMAT_HOME of the test's own (the datasets and the feature cache it makes go there):
    set in this process for in-process commands; returned as the environment of a subprocess."""
    home = str(tmp_path / "home")
    monkeypatch.setenv("DIALMAT_HOME", home)
    return dict(os.environ, DIALMAT_HOME=home)


@pytest.fixture(scope="session")
def tiny_ablation_results(tiny_dataset, tmp_path_factory):
    """The launcher tests' tiny ablation (`tiny_ablation.tiny_config`) run to its end under the
    local launcher, once per session, in a DIALMAT_HOME of its own: what every launcher, and
    every interrupted and resumed ablation, must give."""
    from tiny_ablation import tiny_config

    from benchmarks.runner import ablate

    saved = os.environ.get("DIALMAT_HOME")
    os.environ["DIALMAT_HOME"] = str(tmp_path_factory.mktemp("tiny-ablation-home"))
    try:
        out = tmp_path_factory.mktemp("tiny-ablation") / "results"
        return ablate.ablate(tiny_config(tiny_dataset), out, jobs=2, progress=False)
    finally:
        os.environ.pop("DIALMAT_HOME") if saved is None else os.environ.update(DIALMAT_HOME=saved)


@pytest.fixture(scope="session")
def perf_quick(tmp_path_factory):
    """`dialmat perf --quick --threads 1 --json PATH`, every suite, run once per session (about
    a minute): its stdout and the JSON it wrote. The perf tests of test_cli and test_perf read
    it."""
    import json
    from types import SimpleNamespace

    from clirun import dialmat

    root = tmp_path_factory.mktemp("perf-quick")
    path = root / "perf.json"
    env = dict(os.environ, DIALMAT_HOME=str(root / "home"))
    proc = dialmat("perf", "--quick", "--threads", "1", "--json", path, env=env, check=True)
    results = json.loads(path.read_text())
    return SimpleNamespace(stdout=proc.stdout, results=results, path=path)
