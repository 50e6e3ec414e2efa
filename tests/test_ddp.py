"""DDP with gloo, 2 CPU processes: the same parameter gradients as one process on the whole batch,
one all-reduce for K passes, and a universal delta that stays identical across ranks."""

import multiprocessing as mp

import pytest
import torch
import torch.distributed as dist
import torch.nn.functional as F
from clirun import join_ranks
from torch import nn
from torch.distributed.algorithms.ddp_comm_hooks.default_hooks import allreduce_hook
from torch.nn.parallel import DistributedDataParallel as DDP

import mat

BATCH, LENGTH, WORLD = 8, 5, 2
# With the gradient of a per-rank *mean* loss, each sample's delta gradient is WORLD times the
# single-process one. m_hat / sqrt(v_hat) is exactly scale-invariant only without eps_div, so the
# comparison uses a negligible one.
TINY_EPS_DIV = 1e-30


class Model(nn.Module):
    def __init__(self):
        super().__init__()
        self.tok = nn.Embedding(20, 6)
        self.head = nn.Sequential(nn.Linear(6, 12), nn.Tanh(), nn.Linear(12, 4))

    def forward(self, tokens):
        return self.head(self.tok(tokens))


def data():
    g = torch.Generator().manual_seed(5)
    return torch.randint(0, 20, (BATCH, LENGTH), generator=g), torch.randint(
        0, 4, (BATCH,), generator=g
    )


def loss_of(model, tokens, labels):
    return F.cross_entropy(model(tokens).mean(dim=1), labels)


def run(model, inner, tokens, labels, ddp_model=None):
    """One ascent step (per-sample sites), then two free steps (a universal site)."""
    pert = mat.MomentPerturbation(inner.tok, eps=0.5, step_size=0.2, eps_div=TINY_EPS_DIV)
    ascent = mat.AdversarialTrainer({"txt": pert}, steps=3, model=ddp_model)
    ascent.step(lambda: loss_of(model, tokens, labels))
    ascent_grads = [p.grad.clone() for p in inner.parameters()]
    pert.remove()
    for p in inner.parameters():
        p.grad = None
    uni = mat.MomentPerturbation(inner.tok, eps=0.5, step_size=0.2, granularity="universal")
    free = mat.AdversarialTrainer({"txt": uni}, mode="free", model=ddp_model)
    for _ in range(2):
        free.step(lambda: loss_of(model, tokens, labels))
    return ascent_grads, uni.delta.clone()


def start(rank, store):
    """This rank's process group, model (seed 0), its DDP wrapper, a list the all-reduces of
    its buckets append to, and its share of the batch."""
    dist.init_process_group("gloo", init_method=f"file://{store}", rank=rank, world_size=WORLD)
    torch.manual_seed(0)
    inner = Model()
    model = DDP(inner)
    calls = []

    def counting(state, bucket):
        calls.append(1)
        return allreduce_hook(state, bucket)

    model.register_comm_hook(dist.group.WORLD, counting)
    tokens, labels = data()
    share = slice(rank * BATCH // WORLD, (rank + 1) * BATCH // WORLD)
    return inner, model, calls, tokens[share], labels[share]


def finish():
    """Tear down only once both ranks are past their last collective: a rank that destroys its
    group while its peer's gloo threads still talk to it can abort at exit ("terminate called
    without an active exception", seen once in CI). The caller drops its DDP wrappers first,
    so that no reducer outlives the group."""
    dist.barrier()
    dist.destroy_process_group()


def spawn(worker, tmp_path):
    """Run `worker(rank, store, out)` on WORLD processes; each rank's saved result."""
    ctx = mp.get_context("spawn")
    outs = [tmp_path / f"rank{r}.pt" for r in range(WORLD)]
    procs = [
        ctx.Process(target=worker, args=(r, tmp_path / "store", outs[r])) for r in range(WORLD)
    ]
    for p in procs:
        p.start()
    codes = join_ranks(procs)
    assert codes == [0] * WORLD, codes
    return [torch.load(o) for o in outs]


def worker(rank, store, out):
    inner, model, calls, tokens, labels = start(rank, store)
    loss_of(model, tokens, labels).backward()  # how many buckets one synced backward reduces
    buckets = len(calls)
    for p in inner.parameters():
        p.grad = None
    calls.clear()
    ascent_grads, delta = run(model, inner, tokens, labels, ddp_model=model)
    torch.save({"grads": ascent_grads, "delta": delta, "buckets": buckets, "calls": calls}, out)
    del model
    finish()


@pytest.mark.slow
def test_ddp_matches_one_process_on_the_whole_batch(tmp_path):
    results = spawn(worker, tmp_path)

    torch.manual_seed(0)
    single = Model()
    tokens, labels = data()
    grads, delta = run(single, single, tokens, labels)

    for res in results:
        for got, want in zip(res["grads"], grads):
            torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-7)
        # ascent: 3 passes, the first two in no_sync(): one synced backward's worth of buckets.
        # free: 2 steps of one synced pass each.
        assert len(res["calls"]) == res["buckets"] * (1 + 2)
        torch.testing.assert_close(res["delta"], delta, rtol=1e-5, atol=1e-7)
    assert torch.equal(results[0]["delta"], results[1]["delta"])


@pytest.fixture(autouse=True)
def _gloo_available():
    if not dist.is_available() or not dist.is_gloo_available():
        pytest.skip("torch.distributed with gloo is not available in this build")


# -- the other methods' schedules under DDP ---------------------------------------------------

METHODS = {  # FreeLB and PGD from zero are deterministic: they can match one process exactly
    "freelb": {"init_mag": 0.0, "adv_lr": 0.2, "max_norm": 0.5},
    "pgd": {"eps": 0.5, "step_size": 0.2},
    "smart": {},
    "r3f": {"eps": 0.1},
    "neftune": {"alpha": 1.0},
}


def method_step(name, model, inner, tokens, labels, ddp_model=None):
    pert = mat.create_perturbation(name, inner.tok, seed=1, **METHODS[name])
    trainer = mat.AdversarialTrainer({"txt": pert}, model=ddp_model)

    def closure():
        logits = model(tokens).mean(dim=1)
        return F.cross_entropy(logits, labels), logits

    for _ in range(2):  # a second step: a reducer left expecting gradients would fail here
        for p in inner.parameters():
            p.grad = None
        trainer.step(closure)
    pert.remove()
    return [p.grad.clone() for p in inner.parameters()]


def method_worker(rank, store, out):
    inner, model, calls, tokens, labels = start(rank, store)
    loss_of(model, tokens, labels).backward()  # one synced backward's buckets
    results = {"buckets": len(calls)}
    for name in METHODS:
        calls.clear()
        grads = method_step(name, model, inner, tokens, labels, ddp_model=model)
        results[name] = {"grads": grads, "calls": len(calls)}
    # find_unused_parameters, as the Hugging Face Trainer sets it: a pass that reaches fewer
    # parameters than the backward does (R3F's noised copy of a detached output) must not
    # make the reducer see a parameter ready twice.
    unused = DDP(inner, find_unused_parameters=True)
    for name in METHODS:
        grads = method_step(name, unused, inner, tokens, labels, ddp_model=unused)
        results[name]["unused_grads"] = grads
    torch.save(results, out)
    del model, unused
    finish()


@pytest.mark.slow
def test_every_schedule_syncs_once_per_step_under_ddp(tmp_path):
    ranks = spawn(method_worker, tmp_path)
    torch.manual_seed(0)
    single = Model()
    tokens, labels = data()
    calls = {name: ranks[0][name]["calls"] for name in METHODS}
    # Every method, whatever its passes: one synced backward per step, 2 steps.
    assert calls == {name: 2 * ranks[0]["buckets"] for name in METHODS}, calls
    for name in METHODS:
        # Both ranks hold the same, all-reduced gradients; with find_unused_parameters too.
        for a, b in zip(ranks[0][name]["grads"], ranks[1][name]["grads"]):
            torch.testing.assert_close(a, b, rtol=0, atol=0)
        for a, b in zip(ranks[0][name]["grads"], ranks[0][name]["unused_grads"]):
            torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-8)
        if name in ("freelb", "pgd"):  # and they are one process's on the whole batch
            want = method_step(name, single, single, tokens, labels)
            for got, expected in zip(ranks[0][name]["grads"], want):
                torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-7)
