"""DistributedDataParallel training on CPU with the gloo backend and 2 processes."""

import os
import socket

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _worker(rank, world, port, out, result_dir):
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(1)
    dist.init_process_group("gloo", rank=rank, world_size=world)
    try:
        from stgs.config import STGSConfig
        from stgs.data import SyntheticDataset
        from stgs.train import train

        cfg = STGSConfig.preset("tiny")
        torch.manual_seed(rank)  # different inits: rank 0's must win
        res = train(cfg, SyntheticDataset(cfg, frames_per_scene=4), 3, out, progress=False, resume=False)
        flat = torch.cat([p.detach().flatten() for p in res["model"].parameters()])
        torch.save({"params": flat, "losses": res["losses"]}, os.path.join(result_dir, f"rank{rank}.pt"))
    finally:
        dist.destroy_process_group()


@pytest.mark.slow
def test_two_process_gloo_training(tmp_path):
    out, res = str(tmp_path / "ckpt"), str(tmp_path)
    mp.spawn(_worker, args=(2, _free_port(), out, res), nprocs=2, join=True)
    r0, r1 = torch.load(os.path.join(res, "rank0.pt")), torch.load(os.path.join(res, "rank1.pt"))
    assert torch.equal(r0["params"], r1["params"])  # the ranks stay in sync
    assert r0["losses"] == r1["losses"] and len(r0["losses"]) == 3
    # rank 0's checkpoint resumes in one process
    from stgs.streaming import load_checkpoint

    model, state = load_checkpoint(os.path.join(out, "last.pt"))
    assert state["step"] == 3
    assert torch.equal(torch.cat([p.detach().flatten() for p in model.parameters()]), r0["params"])


def test_each_torchrun_process_gets_its_own_warp_cache():
    import os

    from stgs_kernels._warp import process_cache_dir

    env = {"LOCAL_RANK": "1", "LOCAL_WORLD_SIZE": "2", "WARP_CACHE_PATH": "/tmp/wc"}
    assert process_cache_dir(env) == os.path.join("/tmp/wc", "rank1")
    assert process_cache_dir({**env, "LOCAL_RANK": "0"}) != process_cache_dir(env)
    assert process_cache_dir({"LOCAL_RANK": "0", "LOCAL_WORLD_SIZE": "1"}) is None  # one process: Warp's default
    assert process_cache_dir({}) is None
    assert process_cache_dir(env, configured="/mine") == "/mine"  # the user's own setting wins
