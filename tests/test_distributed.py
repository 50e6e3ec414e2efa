"""policies.distributed: one process sets nothing up; under a torchrun-like environment (2 gloo
processes) the block has a process group, the collectives combine ranks, and it is gone after."""

import multiprocessing as mp
import os
import socket

import pytest
import torch
import torch.distributed as dist
from clirun import join_ranks

from policies.distributed import all_ranks, barrier, distributed, gather, global_sum, rank_world

WORLD = 2


@pytest.mark.parametrize("world_size", [None, "1"])
def test_one_process_yields_the_device_and_starts_no_group(world_size, monkeypatch):
    if world_size is None:
        monkeypatch.delenv("WORLD_SIZE", raising=False)
    else:
        monkeypatch.setenv("WORLD_SIZE", world_size)
    with distributed("cuda:1") as device:  # no GPU needed: nothing is set up
        assert device == "cuda:1"
        assert not dist.is_initialized()
        assert rank_world() == (0, 1)
    assert not dist.is_initialized()


def worker(rank, port, out):
    os.environ.update(
        {
            "WORLD_SIZE": str(WORLD),
            "RANK": str(rank),
            "LOCAL_RANK": str(rank),
            "MASTER_ADDR": "127.0.0.1",
            "MASTER_PORT": str(port),
        }
    )
    with distributed("cpu") as device:
        inside = dist.is_initialized()
        found = {
            "device": device,
            "rank_world": rank_world(),
            "sum": global_sum(0.5 + rank, WORLD),  # 0.5 + 1.5
            "gather": gather({"rank": rank}, WORLD),
            "all_true": all_ranks(True, WORLD),
            "one_false": all_ranks(rank == 0, WORLD),
        }
        barrier(WORLD)
    torch.save({**found, "inside": inside, "after": dist.is_initialized()}, out)


@pytest.mark.slow
def test_under_torchrun_a_gloo_group_serves_the_block(tmp_path):
    if not dist.is_available() or not dist.is_gloo_available():
        pytest.skip("torch.distributed with gloo is not available in this build")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ctx = mp.get_context("spawn")
    outs = [tmp_path / f"rank{r}.pt" for r in range(WORLD)]
    procs = [ctx.Process(target=worker, args=(r, port, outs[r])) for r in range(WORLD)]
    for p in procs:
        p.start()
    codes = join_ranks(procs)
    assert codes == [0] * WORLD, codes
    for rank, out in enumerate(outs):
        got = torch.load(out)
        assert got["inside"] and not got["after"]
        assert got["device"] == "cpu" and got["rank_world"] == (rank, WORLD)
        assert got["sum"] == 2.0
        assert got["gather"] == [{"rank": 0}, {"rank": 1}]
        assert got["all_true"] is True and got["one_false"] is False
