"""Our ops beside the CUDA extensions users build today, in one process, on the same inputs.

    python benchmarks/peers.py --gaussianformer ~/GaussianFormer --json peers.json      # CUDA
    python benchmarks/peers.py --device cpu --small                                    # smoke run, ours only
    python benchmarks/peers.py --from-json peers.json                                  # its Markdown table

Peers (imported from the user's own builds, never shipped with this project):
  * GaussianFormer's ``LocalAggregator`` (``model/head/localagg``), GaussianFormer-2's probabilistic one
    (``model/head/localagg_prob``) and Sparse4D's ``DeformableAggregationFunction`` as GaussianFormer ships it
    (``model/encoder/gaussian_encoder/ops``), each built in the checkout given by ``--gaussianformer`` with its
    own ``setup.py``: ``TORCH_CUDA_ARCH_LIST=9.0 python3 setup.py build_ext --inplace`` in each folder
    (``benchmarks/build_peers.sh <checkout>`` does the three);
  * spconv 2.x ``SubMConv3d`` (``spconv-cu126``, needs ``cumm-cu126``) and spconv-triton's, where installed.
A peer that cannot be imported is skipped and the reason printed; our rows are timed all the same.

Rows (B = 1, nuScenes sizes: 200 x 200 x 16 voxels of 0.5 m, 18 channels; ``--small`` shrinks them):
  splat_a    additive, K = 25,600, scales U[0.08, 0.64] m, cube support, 3 sigma, every voxel queried
  splat_b    the same with K = 144,000, scales U[0.08, 0.32] m
  prob_a     probabilistic (GaussianFormer-2), K = 25,600, U[0.08, 0.64] m, 3 sigma
  prob_c     probabilistic, K = 25,600, U[0.01, 1.8] m, 4 sigma
  daf        deformable aggregation, 25,600 x 13 points, 6 cameras, 4 levels x 128 channels, locations given
  daf_proj   the same from 3D points: GaussianFormer's torch projection + the CUDA op vs ``sample_multiview``
  subm       submanifold conv 128 -> 128, kernel 5, 25,600 Gaussians in distinct voxels, rulebook built per call
Each impl: forward (no grad) and forward+backward medians (CUDA events), peak memory above the inputs, and
its agreement with the peer: ``max |ours - peer| / max |peer|`` for the output(s) and every input gradient,
from one call of each on the same inputs and output gradients. ``--host-times`` adds each impl's host time per call
(calls issued back to back) and, on CUDA, its GPU kernel time per call. ``--host-profile DIR`` and ``--timeline
DIR`` write where each impl's time goes: cProfile and kernel tables, and a traced call's host ops, launches and GPU
kernels in time order with the GPU's idle time in it.

On CUDA, autograd runs a backward on its own device thread, on another core than the forward's, and the Python
objects both directions touch then move between the two cores' caches: every torch call and launch on the host
path costs more than on one thread (``docs/design.md``). ``--backward-on-caller`` times every impl with the
backward on the calling thread instead (``torch.autograd.set_multithreading_enabled(False)``, what a training
loop can set; ``stgs train`` does).
"""

from __future__ import annotations

import argparse
import functools
import importlib
import importlib.util
import json
import math
import os
import sys
import time

import torch

from stgs_kernels import (
    GridSpec,
    SubmanifoldConv3d,
    gaussian_neighbours,
    sample_multiview,
    splat_gaussians_cov,
    submanifold_conv3d,
)
from stgs_kernels.compat.gaussianformer import LocalAggregator, ProbLocalAggregator
from stgs_kernels.compat.sparse4d import DeformableAggregationFunction
from stgs_kernels.splat.reference import quaternion_to_matrix
from stgs_kernels.testing import surround_lidar2img

from common import (
    backward_thread,
    backward_thread_argument,
    device_name,
    host_and_kernel_ms,
    measure,
    measure_graphed,
    repeats_of,
    run_arguments,
    with_graphed_ops,
    write_json,
)

PC_RANGE = (-50.0, -50.0, -5.0, 50.0, 50.0, 3.0)
VOXEL = 0.5
IMAGE = (864, 1600)
LEVELS = [(108, 200), (54, 100), (27, 50), (14, 25)]

# name: (description, workload); sizes are the nuScenes ones, --small divides K and shrinks the grid
ROWS = {
    "splat_a": ("additive splat, K = 25,600, scales U[0.08, 0.64], cube, 3 sigma",
                dict(K=25_600, scale=(0.08, 0.64), sigma=3.0, mode="additive")),
    "splat_b": ("additive splat, K = 144,000, scales U[0.08, 0.32]",
                dict(K=144_000, scale=(0.08, 0.32), sigma=3.0, mode="additive")),
    "prob_a": ("probabilistic splat, K = 25,600, U[0.08, 0.64]",
               dict(K=25_600, scale=(0.08, 0.64), sigma=3.0, mode="probabilistic")),
    "prob_c": ("probabilistic splat, K = 25,600, U[0.01, 1.8], 4 sigma",
               dict(K=25_600, scale=(0.01, 1.8), sigma=4.0, mode="probabilistic")),
    "daf": ("deformable aggregation, 25,600 x 13 points, 6 cams, 4 levels x 128 ch, locations given",
            dict(Q=25_600, P=13, C=128)),
    "daf_proj": ("the same with the projection", dict(Q=25_600, P=13, C=128)),
    "subm": ("submanifold conv 128 -> 128, k 5, 25,600 Gaussians in distinct voxels, rulebook included",
             dict(K=25_600, C=128)),
}


# ------------------------------------------------------------------------------------------------ peers


def _import_from(folder: str, package: str, alias: str):
    """Import ``package`` from ``folder`` under the name ``alias`` (GaussianFormer's op packages have generic
    names such as ``ops``; an alias keeps them apart from anything else on ``sys.path``)."""
    init = os.path.join(folder, package, "__init__.py")
    if not os.path.exists(init):
        raise ImportError(f"{init} not found")
    spec = importlib.util.spec_from_file_location(alias, init,
                                                  submodule_search_locations=[os.path.join(folder, package)])
    module = importlib.util.module_from_spec(spec)
    sys.modules[alias] = module
    try:
        spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[alias]
        raise
    return module


def load_peers(gaussianformer) -> tuple[dict, dict]:
    """``(peers, skipped)``: importable peer modules by name, and the reason for each one that is not."""
    peers, skipped = {}, {}
    wanted = {"localagg": ("model/head/localagg", "local_aggregate"),
              "localagg_prob": ("model/head/localagg_prob", "local_aggregate_prob"),
              "daf": ("model/encoder/gaussian_encoder", "ops")}
    for name, (sub, package) in wanted.items():
        if not gaussianformer:
            skipped[name] = "no --gaussianformer checkout given"
            continue
        try:
            peers[name] = _import_from(os.path.join(gaussianformer, sub), package, f"gaussianformer_{name}")
        except Exception as e:  # a missing build shows up as any of several errors
            skipped[name] = f"{type(e).__name__}: {e}"
    for name, module in (("spconv", "spconv.pytorch"), ("spconv_triton", "spconv_triton.pytorch")):
        try:
            peers[name] = importlib.import_module(module)
        except Exception as e:
            skipped[name] = f"{type(e).__name__}: {e}"
    return peers, skipped


# ------------------------------------------------------------------------------------------------ timing


def _tuple(x):
    return tuple(x) if isinstance(x, (tuple, list)) else (x,)


def output_grads(fn, seed=1):
    """Random output gradients for the float outputs of ``fn()`` (fixed by ``seed``, shared by every impl)."""
    gen = torch.Generator().manual_seed(seed)
    return [torch.randn(o.shape, generator=gen, dtype=torch.float32).to(o.device) for o in _tuple(fn())]


def run_with_grads(fn, wrt, grads):
    """Outputs of ``fn()`` and the gradients of ``sum(out * grad)`` with respect to ``wrt``."""
    outs = _tuple(fn())
    pairs = [(o, g) for o, g in zip(outs, grads) if o.requires_grad]
    got = torch.autograd.grad([o for o, _ in pairs], wrt, [g.to(o.dtype) for o, g in pairs], allow_unused=True)
    return outs, got


# set by --host-profile: where each impl's host and kernel profiles are written; by --timeline: where each impl's
# call timelines are written; by --profiler-range: the impls
# given one more call of each kind inside cudaProfilerStart/Stop; by --cuda-graphs: also time graph replays, of
# the calls left in "pending" until every row's eager timing and agreement are done
PROFILE = {"dir": None, "range": (), "graphs": False, "pending": [], "timeline": None, "half": False, "host": False,
           "graphed_ops": False}


def half_leaf(t: torch.Tensor, dtype=torch.bfloat16) -> torch.Tensor:
    """``t``'s values as a fresh leaf in ``dtype`` (a payload of the ``--half`` rows)."""
    return t.detach().to(dtype).requires_grad_()


def _calls(fn, wrt, grads) -> tuple:
    """``fn``'s two timed calls: the forward without grad, the forward+backward of :func:`run_with_grads`."""
    def fwd():
        with torch.no_grad():
            return fn()

    def fwd_bwd():
        return run_with_grads(fn, wrt, grads)
    return fwd, fwd_bwd


def _host_times(fwd, fwd_bwd, device) -> dict:
    return {kind: host_and_kernel_ms(call, device) for kind, call in (("forward", fwd), ("forward_backward", fwd_bwd))}


def time_impl(fn, wrt, grads, device, repeats, warmup=2, label=None) -> dict:
    fwd, fwd_bwd = _calls(fn, wrt, grads)
    row = measure(fwd, fwd_bwd, device, repeats, warmup)
    if PROFILE["host"]:
        row["host"] = _host_times(fwd, fwd_bwd, device)
    if PROFILE["graphed_ops"] and device.type == "cuda" and label and not label.endswith("_peer"):
        row["graphed_ops"] = time_graphed_ops(fn, wrt, grads, device, repeats, warmup, label)
    # ours only (the peers' calls are labelled "..._peer", or not at all), timed at the end of the run (see
    # time_pending_graphs)
    if PROFILE["graphs"] and device.type == "cuda" and label and not label.endswith("_peer"):
        PROFILE["pending"].append((label, row, fwd, fwd_bwd, device, repeats, warmup))
    if device.type == "cuda" and label and label.endswith(tuple("_" + n for n in PROFILE["range"])):
        profiler_range(fwd, fwd_bwd, label)
    if PROFILE["dir"] and label:
        for kind, call in (("fwd", fwd), ("fwd_bwd", fwd_bwd)):
            profile_host(call, device, os.path.join(PROFILE["dir"], f"{label}.{kind}.txt"))
            if device.type == "cuda":
                profile_kernels(call, device, os.path.join(PROFILE["dir"], f"{label}.{kind}.kernels.txt"))
    if PROFILE["timeline"] and label:
        for kind, call in (("fwd", fwd), ("fwd_bwd", fwd_bwd)):
            timeline(call, device, os.path.join(PROFILE["timeline"], f"{label}.{kind}.timeline.txt"))
    return row


def time_graphed_ops(fn, wrt, grads, device, repeats, warmup, label=None) -> dict:
    """The same calls with every op of ours in them replayed as a CUDA graph (``stgs_kernels.cuda_graphs``),
    still in autograd's default mode: medians, host and kernel ms (with ``--host-times``), and the largest
    difference of any output or gradient from the eager call's, relative to its scale."""
    fwd, fwd_bwd = (with_graphed_ops(call) for call in _calls(fn, wrt, grads))
    eager_out, eager_grads = run_with_grads(fn, wrt, grads)
    r = measure(fwd, fwd_bwd, device, repeats, warmup)
    outs, got = fwd_bwd()
    r["difference_from_eager"] = max(
        [relative_error(a, b) for a, b in zip(_tuple(outs), _tuple(eager_out)) if isinstance(a, torch.Tensor)]
        + [relative_error(a, b) for a, b in zip(got, eager_grads) if a is not None and b is not None])
    if PROFILE["host"]:
        r["host"] = _host_times(fwd, fwd_bwd, device)
    if PROFILE["dir"] and label:
        for kind, call in (("fwd", fwd), ("fwd_bwd", fwd_bwd)):
            profile_host(call, device, os.path.join(PROFILE["dir"], f"{label}.graphed.{kind}.txt"))
    return r


def time_graphed(fwd, fwd_bwd, device, repeats, warmup) -> dict:
    """Forward and forward+backward medians (ms) of CUDA-graph replays of the calls (``common.measure_graphed``):
    the GPU time without the host's issuing, what a model captured whole sees; ``{"error": why}`` for a call that
    cannot be captured (a host synchronisation inside, as in ops that size their outputs from the GPU)."""
    try:
        r = measure_graphed(fwd, fwd_bwd, device, repeats, warmup)
    except Exception as e:  # noqa: BLE001 (any capture failure is reported, not fatal)
        torch.cuda.synchronize(device)
        return {"error": f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"[:200]}
    return {"forward_ms": r["forward_ms"], "forward_backward_ms": r["forward_backward_ms"]}


def time_pending_graphs() -> None:
    """Time the graph replays of the calls ``time_impl`` left pending (each result gains ``"graphed"``) and print
    them. They come after every row's eager timing and agreement check because a failed capture can leave the
    later calls of a peer's CUDA extension returning wrong outputs (seen in the fourth GPU run: BENCHMARKS.md's git
    history), which would void the figures measured after it."""
    pending, PROFILE["pending"] = PROFILE["pending"], []
    if pending:
        print("\nCUDA graph replays of our calls, fwd / fwd+bwd ms (the kernels without the host's issuing):")
    for label, row, fwd, fwd_bwd, device, repeats, warmup in pending:
        g = row["graphed"] = time_graphed(fwd, fwd_bwd, device, repeats, warmup)
        print(f"  {label:<34} " + (f"not captured ({g['error']})" if "error" in g else
                                   f"{g['forward_ms']:9.2f} / {g['forward_backward_ms']:9.2f} ms"))


def profiler_range(fwd, fwd_bwd, label) -> None:
    """One warm call of each kind between ``cudaProfilerStart`` and ``cudaProfilerStop``, each in an NVTX range
    named ``label.fwd`` / ``label.fwd_bwd``: what ``ncu --profile-from-start off --nvtx`` profiles of a run."""
    for kind, call in (("fwd", fwd), ("fwd_bwd", fwd_bwd)):
        torch.cuda.synchronize()
        torch.cuda.profiler.start()
        torch.cuda.nvtx.range_push(f"{label}.{kind}")
        call()
        torch.cuda.nvtx.range_pop()
        torch.cuda.synchronize()
        torch.cuda.profiler.stop()


def profile_kernels(fn, device, path, calls=10) -> None:
    """torch.profiler table of ``calls`` calls queued back to back, sorted by GPU time, headed by the GPU kernel
    time per call (device-side events only) beside the host time to issue a call: kernels << host means the
    call is host-bound."""
    from torch.profiler import ProfilerActivity, profile

    from common import kernel_ms

    torch.cuda.synchronize(device)
    t0 = time.perf_counter()
    for _ in range(calls):
        fn()
    host = (time.perf_counter() - t0) / calls * 1e3
    torch.cuda.synchronize(device)
    with profile(activities=[ProfilerActivity.CPU, ProfilerActivity.CUDA]) as prof:
        for _ in range(calls):
            fn()
        torch.cuda.synchronize(device)
    table = prof.key_averages().table(sort_by="self_device_time_total", row_limit=30, max_name_column_width=70)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as fh:
        fh.write(f"host {host:.3f} ms to issue a call, kernels {kernel_ms(prof, calls):.3f} ms per call\n{table}")


def profile_host(fn, device, path, calls=30) -> None:
    """cProfile of ``calls`` calls queued back to back (one synchronisation at the end): where the host's
    time goes, by function, sorted by own time."""
    import cProfile
    import io
    import pstats

    prof = cProfile.Profile()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    t0 = time.perf_counter()
    prof.enable()
    for _ in range(calls):
        fn()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    prof.disable()
    wall = (time.perf_counter() - t0) / calls * 1e3
    out = io.StringIO()
    pstats.Stats(prof, stream=out).sort_stats("tottime").print_stats(40)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as fh:
        fh.write(f"{calls} calls, {wall:.3f} ms per call under the profiler\n{out.getvalue()}")


# the trace events a timeline lists: host ops, CUDA runtime and driver calls (the launches), and the GPU's work
TIMELINE_CATEGORIES = ("cpu_op", "user_annotation", "cuda_runtime", "cuda_driver", "kernel", "gpu_memcpy",
                       "gpu_memset")
GPU_CATEGORIES = ("kernel", "gpu_memcpy", "gpu_memset")


def timeline_lines(events: list, marker: str = "timeline_call") -> list:
    """A chrome trace's events (``traceEvents``) of the call annotated ``marker`` in time order, as text lines: the
    call's length and how long the GPU sat idle between its start and the GPU's last work for it (host-bound
    calls: the GPU waiting for the host), then one line per event, ``start duration thread category name`` in
    microseconds from the call's start (the GPU's work listed up to its end, after the host's call returns)."""
    calls = [e for e in events if e.get("ph") == "X" and e.get("name") == marker and e.get("cat") == "user_annotation"]
    if not calls:
        return [f"no event named {marker!r} in the trace"]
    call = max(calls, key=lambda e: e["ts"])
    t0, t1 = call["ts"], call["ts"] + call["dur"]
    gpu = sorted((e for e in events if e.get("ph") == "X" and e.get("cat") in GPU_CATEGORIES and e["ts"] >= t0),
                 key=lambda e: e["ts"])
    # the GPU's work for this call: what starts before the host's call ends, then what starts within 1 ms of
    # the GPU's last work for it (later work is another call's)
    mine, end = [], t0
    for e in gpu:
        if e["ts"] > t1 and e["ts"] > end + 1000:
            break
        mine.append(e)
        end = max(end, e["ts"] + e["dur"])
    busy, covered = 0.0, t0
    for e in mine:
        start, stop = max(e["ts"], covered), e["ts"] + e["dur"]
        if stop > start:
            busy += stop - start
            covered = stop
    last = max(t1, end)
    shown = sorted((e for e in events if e.get("ph") == "X" and e.get("cat") in TIMELINE_CATEGORIES
                    and t0 <= e["ts"] <= last), key=lambda e: e["ts"])
    lines = [f"call {call['dur']:.1f} us on the host; GPU work ends at {end - t0:.1f} us, busy {busy:.1f} us, "
             f"idle {end - t0 - busy:.1f} us before it", "   start us      dur us  thread  category        name"]
    for e in shown:
        lines.append(f"{e['ts'] - t0:10.1f} {e['dur']:11.1f}  {str(e.get('tid'))[-6:]:>6}  {e['cat']:<15} "
                     f"{str(e['name'])[:100]}")
    return lines


def timeline(fn, device, path) -> None:
    """:func:`timeline_lines` of one warm call of ``fn`` traced by torch.profiler (host and, on CUDA, GPU
    activity), written to ``path``."""
    import tempfile

    from torch.profiler import ProfilerActivity, profile

    cuda = device.type == "cuda"
    sync = (lambda: torch.cuda.synchronize(device)) if cuda else (lambda: None)
    fn()
    sync()
    with profile(activities=[ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if cuda else [])) as prof:
        with torch.profiler.record_function("timeline_call"):
            fn()
        sync()
    with tempfile.TemporaryDirectory() as d:
        trace = os.path.join(d, "trace.json")
        prof.export_chrome_trace(trace)
        with open(trace) as fh:
            events = json.load(fh)["traceEvents"]
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as fh:
        fh.write("\n".join(timeline_lines(events)) + "\n")


def relative_error(ours: torch.Tensor, peer: torch.Tensor) -> float:
    """``max |ours - peer| / max |peer|`` (non-finite entries count as infinitely far)."""
    if ours is None or peer is None:
        return math.nan if ours is not peer else 0.0
    ours, peer = ours.detach().double(), peer.detach().double().reshape(ours.shape)
    scale = peer.abs().max().item() if peer.numel() else 0.0
    diff = (ours - peer).abs()
    diff = torch.where(torch.isfinite(diff), diff, torch.full_like(diff, math.inf))
    worst = diff.max().item() if diff.numel() else 0.0
    return worst / scale if scale > 0 else worst


def agreement(ours_fn, peer_fn, wrt, names, grads, out_names) -> dict:
    """Relative error of each output and each input gradient of ``ours_fn`` against ``peer_fn``."""
    ours_out, ours_grad = run_with_grads(ours_fn, wrt, grads)
    peer_out, peer_grad = run_with_grads(peer_fn, wrt, grads)
    res = {f"out:{n}": relative_error(a, b) for n, a, b in zip(out_names, ours_out, peer_out)}
    res.update({f"grad:{n}": relative_error(a, b) for n, a, b in zip(names, ours_grad, peer_grad)})
    return res


# ------------------------------------------------------------------------------------------------ workloads


def grid_for(small: bool) -> GridSpec:
    if small:
        return GridSpec(origin=(-8.0, -8.0, -2.0), voxel_size=VOXEL, shape=(32, 32, 8))
    return GridSpec.from_pc_range(list(PC_RANGE), VOXEL)


def splat_inputs(K, scale, grid: GridSpec, device, C=18, seed=0):
    """GaussianFormer's head inputs: every voxel centre as ``pts [1, N, 3]``, means inside the grid, scales
    U[scale], random rotations, ``cov3D`` the inverse covariance ``[1, K, 3, 3]``, opacities ``[1, K]``."""
    gen = torch.Generator().manual_seed(seed)
    lo = torch.tensor(grid.origin)
    ext = torch.tensor(grid.shape, dtype=torch.float32) * grid.voxel_size
    means = lo + torch.rand(1, K, 3, generator=gen) * ext * 0.999
    scales = torch.rand(1, K, 3, generator=gen) * (scale[1] - scale[0]) + scale[0]
    R = quaternion_to_matrix(torch.nn.functional.normalize(torch.randn(1, K, 4, generator=gen), dim=-1))
    inv_cov = R @ torch.diag_embed(scales ** -2) @ R.transpose(-1, -2)
    opac = torch.rand(1, K, generator=gen)
    sem = torch.randn(1, K, C, generator=gen)
    X, Y, Z = grid.shape
    idx = torch.stack(torch.meshgrid(torch.arange(X), torch.arange(Y), torch.arange(Z), indexing="ij"), -1)
    pts = (lo + (idx.reshape(1, -1, 3).float() + 0.5) * grid.voxel_size)
    leaves = [t.to(device).requires_grad_() for t in (means, opac, sem, inv_cov)]
    return pts.to(device), leaves, scales.to(device)


def splat_row(w, grid, device, peers, repeats, small):
    K = max(w["K"] // 100, 50) if small else w["K"]
    pts, (means, opac, sem, inv_cov), scales = splat_inputs(K, w["scale"], grid, device)
    wrt, names = [means, opac, sem, inv_cov], ["means3D", "opacities", "semantics", "cov3D"]
    X, Y, Z = grid.shape
    args = (w["sigma"], X, Y, Z, list(grid.origin), grid.voxel_size)
    prob = w["mode"] == "probabilistic"
    ours = (ProbLocalAggregator if prob else LocalAggregator)(*args).to(device)
    impls = {"compat": lambda: ours(pts, means, opac, sem, scales, inv_cov)}
    max_scales = scales.amax(-1)
    for algorithm in ("scatter", "gather"):
        impls["native" if algorithm == "scatter" else "native.gather"] = functools.partial(
            splat_gaussians_cov, means, inv_cov, opac, sem, grid, mode=w["mode"], support="cube", sigma=w["sigma"],
            max_scales=max_scales, extras=prob, algorithm=algorithm)
    out_names = ["logits", "bin_logits", "density"] if prob else ["logits"]
    peer_name = "localagg_prob" if prob else "localagg"
    peer = None
    if peer_name in peers:
        module = peers[peer_name]
        peer_module = module.LocalAggregator(*args).to(device)
        peer = lambda: peer_module(pts, means, opac, sem, scales, inv_cov)  # noqa: E731
    row = {"K": K, "impls": {}}
    for name, fn in [("peer", peer)] + list(impls.items()):
        if fn is None:
            continue
        row["impls"][name] = time_impl(fn, wrt, output_grads(fn), device, repeats,
                                       label=f"{w['mode']}_{K}_{name.replace('.', '_')}")
    if PROFILE["half"]:  # bfloat16 semantics (an autocast head's), the outputs in bfloat16
        sem_h = half_leaf(sem)
        fn = lambda: ours(pts, means, opac, sem_h, scales, inv_cov)  # noqa: E731
        row["impls"]["compat bfloat16"] = time_impl(fn, [means, opac, sem_h, inv_cov], output_grads(fn), device,
                                                    repeats, label=f"{w['mode']}_{K}_compat_bfloat16")
    if peer is not None:
        grads = output_grads(peer)
        row["agreement"] = agreement(impls["compat"], peer, wrt, names, grads, out_names)
        if prob:
            row["fallback"] = prob_fallback_disagreement(ours, peer_module, pts, means, opac, sem, scales, inv_cov,
                                                         C=sem.shape[-1])
    return row


def prob_fallback_disagreement(ours, peer, pts, means, opac, sem, scales, inv_cov, C) -> dict:
    """Where the peer returns its uniform fallback (first C - 1 channels 1/(C - 1), last 0) but ours does not,
    and how far apart the two are elsewhere: GaussianFormer-2's probability sum falls to its 1e-9 threshold in
    voxels that hold large Gaussians, where ours still finds the mixture."""
    with torch.no_grad():
        a, b = ours(pts, means, opac, sem, scales, inv_cov)[0], peer(pts, means, opac, sem, scales, inv_cov)[0]
        fallback = torch.full((C,), 1.0 / (C - 1), device=a.device)
        fallback[-1] = 0
        peer_fb = (b == fallback).all(-1)
        ours_fb = (a == fallback).all(-1)
        held = ~ours_fb
        both = held & ~peer_fb
        rest = relative_error(a[both], b[both]) if bool(both.any()) else 0.0
        return {"voxels": int(a.shape[0]), "ours_fallback": int(ours_fb.sum()), "peer_fallback": int(peer_fb.sum()),
                "peer_fallback_where_ours_has_gaussians": float((peer_fb & held).sum() / held.sum().clamp_min(1)),
                "relative_error_elsewhere": rest}


def sampling_inputs(Q, P, C, device, small, seed=0):
    gen = torch.Generator().manual_seed(seed)
    shapes = [(max(h // 4, 2), max(w // 4, 2)) for h, w in LEVELS] if small else LEVELS
    image = (IMAGE[0] // 4, IMAGE[1] // 4) if small else IMAGE
    N, G = 6, 4
    lo = torch.tensor([-50.0, -50.0, -5.0])
    hi = torch.tensor([50.0, 50.0, 3.0])
    pts = (torch.rand(1, Q, 1, 3, generator=gen) * (hi - lo) + lo) + 0.5 * torch.randn(1, Q, P, 3, generator=gen)
    cams = surround_lidar2img(1, N, image, fov_deg=70.0).float()
    S = sum(h * w for h, w in shapes)
    feat = torch.randn(1, N, S, C, generator=gen)
    weights = torch.rand(1, Q, P, N, len(shapes), G, generator=gen)
    table = torch.tensor(shapes, dtype=torch.int32)
    sizes = table[:, 0] * table[:, 1]
    start = (sizes.cumsum(0) - sizes).int()
    return (feat.to(device).requires_grad_(), table.to(device), start.to(device), pts.to(device).requires_grad_(),
            cams.to(device), weights.to(device).requires_grad_(), image)


def torch_projection(points, lidar2img, image):
    """GaussianFormer's way of projecting (its ``project_points``, written here from its behaviour): homogeneous
    points times ``lidar2img``, divided by the depth clamped at 1e-5, normalised by the image size; visible
    where the depth exceeds 1e-5 and ``0 < u, v < 1``. ``[1, Q, P, 3]`` -> ``[1, Q * P, N, 2]``, ``[1, Q * P, N]``."""
    B, Q, P, _ = points.shape
    homo = torch.cat([points, torch.ones_like(points[..., :1])], -1).reshape(B, Q * P, 1, 4, 1)
    p = (lidar2img[:, None] @ homo).squeeze(-1)  # [B, QP, N, 4]
    depth = p[..., 2]
    uv = p[..., :2] / p[..., 2:3].clamp(min=1e-5)
    uv = uv / torch.tensor([image[1], image[0]], dtype=uv.dtype, device=uv.device)
    mask = (depth > 1e-5) & (uv[..., 0] > 0) & (uv[..., 0] < 1) & (uv[..., 1] > 0) & (uv[..., 1] < 1)
    return uv, mask


def sampling_rows(w, device, peers, repeats, small, with_projection):
    Q = max(w["Q"] // 100, 64) if small else w["Q"]
    feat, table, start, pts, cams, weights, image = sampling_inputs(Q, w["P"], w["C"], device, small)
    P, N, L, G = weights.shape[2:]
    with torch.no_grad():
        uv, mask = torch_projection(pts, cams, image)
    locs = uv.detach()
    # a leaf of its own (same values): a gradient taken with respect to a view made outside the timed call sent
    # compat.sparse4d's forward+backward capture through that view's backward, which failed it
    daf_weights = weights.detach().reshape(1, Q * P, N, L, G).requires_grad_()
    have_peer = "daf" in peers
    if with_projection:
        wrt, names = [feat, pts, weights], ["features", "points", "weights"]
        out_names = ["features"]
        ours = {"sample_multiview": lambda: sample_multiview(feat, pts, cams, image, weights, spatial_shapes=table,
                                                             level_start_index=start, check_cameras=False)}

        def peer():
            uv_, mask_ = torch_projection(pts, cams, image)
            wm = (weights * mask_.reshape(1, Q, P, N)[..., None, None]).reshape(1, Q * P, N, L, G)
            out = peers["daf"].DeformableAggregationFunction.apply(feat, table, start, uv_, wm)
            return out.reshape(1, Q, P, -1).sum(2)
    else:
        locs.requires_grad_()
        wrt, names = [feat, locs, daf_weights], ["mc_ms_feat", "sampling_location", "weights"]
        out_names = ["features"]
        ours = {"compat.sparse4d": lambda: DeformableAggregationFunction.apply(feat, table, start, locs, daf_weights)}

        def peer():
            return peers["daf"].DeformableAggregationFunction.apply(feat, table, start, locs, daf_weights)
    row = {"Q": Q, "P": P, "visible_share": float(mask.float().sum(-1).clamp(max=1).mean()), "impls": {}}
    impls = ([("peer", peer)] if have_peer else []) + list(ours.items())
    grads = output_grads(impls[0][1])
    for name, fn in impls:
        row["impls"][name] = time_impl(fn, wrt, grads, device, repeats,
                                       label=("daf_proj_" if with_projection else "daf_") + name.replace(".", "_"))
    if PROFILE["half"]:  # bfloat16 features (an autocast FPN's), read as stored; the peer has float32 only
        feat_h = half_leaf(feat)
        if with_projection:
            name, fn = "sample_multiview bfloat16", lambda: sample_multiview(
                feat_h, pts, cams, image, weights, spatial_shapes=table, level_start_index=start, check_cameras=False)
        else:
            name, fn = "compat.sparse4d bfloat16", lambda: DeformableAggregationFunction.apply(
                feat_h, table, start, locs, daf_weights)
        row["impls"][name] = time_impl(fn, [feat_h, *wrt[1:]], grads, device, repeats,
                                       label=("daf_proj_" if with_projection else "daf_") + "bfloat16")
    if have_peer:
        row["agreement"] = agreement(impls[1][1], peer, wrt, names, grads, out_names)
    return row


def distinct_voxel_means(K, grid: GridSpec, seed=0):
    """``[1, K, 3]``: K Gaussians in K distinct voxels (near their centres), and their ``[K, 3]`` voxel index."""
    gen = torch.Generator().manual_seed(seed)
    X, Y, Z = grid.shape
    flat = torch.randperm(X * Y * Z, generator=gen)[:K]
    idx = torch.stack([flat // (Y * Z), (flat // Z) % Y, flat % Z], -1)
    jitter = (torch.rand(K, 3, generator=gen) - 0.5) * 0.5 * grid.voxel_size
    means = torch.tensor(grid.origin) + (idx.float() + 0.5) * grid.voxel_size + jitter
    return means[None], idx


def subm_row(w, grid, device, peers, repeats, small):
    K = max(w["K"] // 100, 64) if small else w["K"]
    C = 32 if small else w["C"]
    gen = torch.Generator().manual_seed(0)
    means, idx = distinct_voxel_means(K, grid)
    means = means.to(device)
    feats = torch.randn(1, K, C, generator=gen).to(device).requires_grad_()
    pc_range = list(grid.origin) + [o + s * grid.voxel_size for o, s in zip(grid.origin, grid.shape)]
    conv = SubmanifoldConv3d(C, C, 5, grid_size=grid.voxel_size, pc_range=pc_range).to(device)
    wrt = [feats, conv.weight]
    impls = {"SubmanifoldConv3d": lambda: conv(feats, means)}
    nb = gaussian_neighbours(means, grid.voxel_size, pc_range, 5)
    k3 = 125
    impls["rulebook reused"] = lambda: submanifold_conv3d(
        feats, nb, conv.weight.reshape(C, k3, C).permute(1, 2, 0))
    indices = torch.cat([torch.zeros(K, 1, dtype=torch.int64), idx], 1).int().to(device)
    row = {"K": K, "C": C, "impls": {}}
    grads = output_grads(impls["SubmanifoldConv3d"])
    peer_fns = {}

    def spconv_call(sp, x, dtype=torch.float32):
        """A peer layer holding our weight (as its own leaf, its gradient compared with ours) and its call on
        ``x``, in ``dtype``."""
        layer = sp.SubMConv3d(C, C, 5, bias=False).to(device=device, dtype=dtype)
        with torch.no_grad():
            layer.weight.copy_(conv.weight.reshape(layer.weight.shape))
        return layer, lambda: layer(sp.SparseConvTensor(x[0], indices, list(grid.shape), 1)).features[None]

    for name in ("spconv", "spconv_triton"):
        if name in peers:
            peer_fns[name] = spconv_call(peers[name], feats)
    for name, (layer, fn) in peer_fns.items():
        row["impls"][name] = time_impl(fn, [feats, layer.weight], grads, device, repeats)
    for name, fn in impls.items():
        row["impls"][name] = time_impl(fn, wrt, grads, device, repeats, label="subm_" + name.replace(" ", "_"))
    if PROFILE["half"]:  # float16 features, as spconv's fp16 path takes them (its weight in float16 too)
        feats_h = half_leaf(feats, torch.float16)
        fn = lambda: conv(feats_h, means)  # noqa: E731
        row["impls"]["SubmanifoldConv3d float16"] = time_impl(fn, [feats_h, conv.weight], grads, device, repeats,
                                                              label="subm_float16")
        if "spconv" in peers:
            layer_h, fn = spconv_call(peers["spconv"], feats_h, torch.float16)
            row["impls"]["spconv float16"] = time_impl(fn, [feats_h, layer_h.weight], grads, device, repeats)
    for name, (layer, fn) in peer_fns.items():
        ours_out, ours_grad = run_with_grads(impls["SubmanifoldConv3d"], wrt, grads)
        peer_out, peer_grad = run_with_grads(fn, [feats, layer.weight], grads)
        row.setdefault("agreement", {})[name] = {
            "out:features": relative_error(ours_out[0], peer_out[0]),
            "grad:features": relative_error(ours_grad[0], peer_grad[0]),
            "grad:weight": relative_error(ours_grad[1], peer_grad[1].reshape(ours_grad[1].shape))}
    return row


# ------------------------------------------------------------------------------------------------ report


def print_row(name, row) -> None:
    print(f"\n{name}: {ROWS[name][0]}")
    peer = next((r for n, r in row["impls"].items() if n in ("peer", "spconv", "spconv_triton")), None)
    for impl, r in row["impls"].items():
        ratio = ""
        if peer is not None and r is not peer:
            ratio = f"   peer / ours: {peer['forward_ms'] / r['forward_ms']:.2f}x fwd, " \
                    f"{peer['forward_backward_ms'] / r['forward_backward_ms']:.2f}x fwd+bwd"
        mb = r["forward_backward_peak_extra_mb"]
        print(f"  {impl:<20} {r['forward_ms']:9.2f} / {r['forward_backward_ms']:9.2f} ms"
              + (f"  {mb:8.1f} MB" if mb is not None else "") + ratio)
        for g in ([r["graphed_ops"]] if "graphed_ops" in r else []):
            ratio = ("" if peer is None else f"   peer / ours: {peer['forward_ms'] / g['forward_ms']:.2f}x fwd, "
                     f"{peer['forward_backward_ms'] / g['forward_backward_ms']:.2f}x fwd+bwd")
            print(f"  {'  graphed ops':<20} {g['forward_ms']:9.2f} / {g['forward_backward_ms']:9.2f} ms"
                  f"  (differs from eager by {g['difference_from_eager']:.1e})" + ratio)
            if "host" in g:
                h = g["host"]
                print(f"  {'':<20} host {h['forward']['host_ms']:.2f} / {h['forward_backward']['host_ms']:.2f} ms "
                      f"a call, kernels {h['forward']['kernel_ms']:.2f} / {h['forward_backward']['kernel_ms']:.2f}")
        if "host" in r:
            h = r["host"]
            kernels = ("" if h["forward"]["kernel_ms"] is None else
                       f", kernels {h['forward']['kernel_ms']:.2f} / {h['forward_backward']['kernel_ms']:.2f}")
            print(f"  {'':<20} host {h['forward']['host_ms']:.2f} / {h['forward_backward']['host_ms']:.2f} ms a call"
                  + kernels)
    if "agreement" in row:
        print("  agreement (max |ours - peer| / max |peer|):", {k: (f"{v:.1e}" if isinstance(v, float) else v)
                                                             for k, v in row["agreement"].items()})
    if "fallback" in row:
        print("  fallback voxels:", row["fallback"])


# the drop-in that stands for us in each row's table line, and the peers in the order they are compared with it
OURS = {"splat_a": "compat", "splat_b": "compat", "prob_a": "compat", "prob_c": "compat", "daf": "compat.sparse4d",
        "daf_proj": "sample_multiview", "subm": "SubmanifoldConv3d"}
PEERS = ("peer", "spconv", "spconv_triton")


def _ms(r) -> str:
    mb = r.get("forward_backward_peak_extra_mb")
    return f"{r['forward_ms']:.2f} / {r['forward_backward_ms']:.2f}" + (f" ({mb:.0f} MB)" if mb is not None else "")


CALLER_NOTE = ("Every backward on the thread that calls it (`torch.autograd.set_multithreading_enabled(False)`, "
               "`--backward-on-caller`), the peers' too.")


def markdown_table(results) -> str:
    """The run as a Markdown table: one line per (row, peer) with our drop-in beside it, the ratios peer / ours
    and the 2x target (half the peer's times), then a line per other impl of ours; rows without a peer show
    ours only. A run with ``--backward-on-caller`` says so in a line above the table."""
    lines = [CALLER_NOTE, ""] if results.get("backward_on_caller") else []
    lines += ["| row | peer | peer fwd / fwd+bwd ms (MB) | ours | ours fwd / fwd+bwd ms (MB) "
              "| peer / ours, fwd, fwd+bwd | 2x target fwd / fwd+bwd ms | at target |",
              "| --- | --- | ---: | --- | ---: | ---: | ---: | --- |"]
    for name, row in results["rows"].items():
        impls = row["impls"]
        ours_name = OURS.get(name) if OURS.get(name) in impls else next(n for n in impls if n not in PEERS)
        ours = impls[ours_name]
        peer_names = [n for n in PEERS if n in impls]
        for peer_name in peer_names:
            peer = impls[peer_name]
            f, fb = peer["forward_ms"] / ours["forward_ms"], peer["forward_backward_ms"] / ours["forward_backward_ms"]
            label = peer_name
            if peer_name == "peer":
                label = "GaussianFormer" if name.startswith(("splat", "prob")) else "Sparse4D (GaussianFormer's)"
            hit = ("yes" if f >= 2 and fb >= 2 else
                   "fwd only" if f >= 2 else "fwd+bwd only" if fb >= 2 else "no")
            lines.append(f"| `{name}` | {label} | {_ms(peer)} | `{ours_name}` | {_ms(ours)} | {f:.2f}x, {fb:.2f}x "
                         f"| {peer['forward_ms'] / 2:.2f} / {peer['forward_backward_ms'] / 2:.2f} | {hit} |")
        if not peer_names:
            lines.append(f"| `{name}` | (not loaded) | | `{ours_name}` | {_ms(ours)} | | | |")
        for other, r in impls.items():
            if other != ours_name and other not in PEERS:
                lines.append(f"| `{name}` | | | `{other}` | {_ms(r)} | | | |")
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    run_arguments(p)
    p.add_argument("--gaussianformer", default=None, help="a GaussianFormer checkout whose three ops are built")
    p.add_argument("--rows", default=",".join(ROWS), help=f"comma list of {', '.join(ROWS)}")
    p.add_argument("--markdown", action="store_true", help="print the run as a Markdown table at the end")
    p.add_argument("--from-json", default=None, metavar="FILE",
                   help="print the Markdown table of an earlier run's JSON and exit (nothing is timed)")
    p.add_argument("--host-profile", default=None,
                   help="a folder for a cProfile of each impl's calls and, on CUDA, its kernel table")
    p.add_argument("--timeline", default=None, metavar="DIR",
                   help="a folder for each impl's timeline of one warm call of each kind: its host ops, launches and "
                        "GPU kernels in time order, and how long the GPU sat idle in it")
    p.add_argument("--host-times", action="store_true",
                   help="also measure each impl's host time per call (calls issued back to back) and, on CUDA, its "
                        "GPU kernel time per call (torch.profiler)")
    p.add_argument("--cuda-graphs", action="store_true",
                   help="also time each impl's calls as CUDA-graph replays (the kernels without the host's issuing)")
    p.add_argument("--graphed-ops", action="store_true",
                   help="also time each impl of ours with its ops replayed as CUDA graphs (stgs_kernels.cuda_graphs), "
                        "in the same autograd mode, and its difference from the eager call")
    p.add_argument("--profiler-range", default="", metavar="IMPLS",
                   help="comma list of impls (e.g. compat,peer) given, after their timing, one more call of each "
                        "kind inside cudaProfilerStart/Stop and an NVTX range (for ncu --profile-from-start off)")
    p.add_argument("--direct-launches", action="store_true",
                   help="launch every kernel through one wp.launch per call (to compare with recorded launches)")
    p.add_argument("--half", action="store_true",
                   help="also time our drop-ins with half payloads (bfloat16 semantics and image features, float16 "
                        "conv features) and spconv's float16 path")
    p.add_argument("--recorded-launches", action="store_true",
                   help="launch every kernel by replaying its recorded launch, on CUDA too")
    backward_thread_argument(p, "every impl's backward, peers' too,")
    args = p.parse_args(argv)
    if args.from_json:
        with open(args.from_json) as f:
            results = json.load(f)
        print(markdown_table(results))
        return results
    with backward_thread(args):
        return run(p, args)


def run(p, args):
    """:func:`main`'s timed run of the parsed ``args`` (``p``: the parser, for its errors)."""
    PROFILE["dir"] = args.host_profile
    PROFILE["timeline"] = args.timeline
    PROFILE["range"] = tuple(n for n in args.profiler_range.split(",") if n)
    PROFILE["graphs"] = args.cuda_graphs
    PROFILE["graphed_ops"] = args.graphed_ops
    PROFILE["half"] = args.half
    PROFILE["host"] = args.host_times
    # both switches change this process only
    if args.direct_launches or args.recorded_launches:
        from stgs_kernels import _warp

        _warp._cpu_launch = _warp._cuda_launch = (_warp._direct_launch if args.direct_launches
                                                  else _warp._recorded_launch)
    device = torch.device(args.device)
    rows = [r for r in args.rows.split(",") if r]
    unknown = sorted(set(rows) - set(ROWS))
    if unknown:
        p.error(f"unknown rows {unknown}: choose from {', '.join(ROWS)}")
    repeats = repeats_of(args, device)
    peers, skipped = load_peers(args.gaussianformer)
    if device.type != "cuda":
        skipped.update({n: "the peers' ops run on CUDA only" for n in list(peers)})
        peers = {}
    grid = grid_for(args.small)
    results = {"device": device_name(device), "torch": torch.__version__, "date": time.strftime("%Y-%m-%d"),
               "repeats": repeats, "small": args.small, "direct_launches": args.direct_launches,
               "recorded_launches": args.recorded_launches,
               "cuda_graphs": args.cuda_graphs, "graphed_ops": args.graphed_ops,
               "backward_on_caller": args.backward_on_caller, "skipped": skipped, "rows": {}}
    print(f"peers on {results['device']} (torch {results['torch']}), medians of {repeats}; fwd / fwd+bwd ms, "
          "peak MB above the inputs (fwd+bwd)"
          + ("; backward on the calling thread" if args.backward_on_caller else ""))
    for name, why in skipped.items():
        print(f"skipped peer {name}: {why}")
    for name in rows:
        w = ROWS[name][1]
        if name.startswith(("splat", "prob")):
            row = splat_row(w, grid, device, peers, repeats, args.small)
        elif name.startswith("daf"):
            row = sampling_rows(w, device, peers, repeats, args.small, with_projection=name == "daf_proj")
        else:
            row = subm_row(w, grid, device, peers, repeats, args.small)
        results["rows"][name] = row
        print_row(name, row)  # as it comes, for a run cut short
        sys.stdout.flush()
        write_json(args.json, results)  # rewritten after every row, for the same reason
        if device.type == "cuda":
            torch.cuda.empty_cache()
    time_pending_graphs()
    write_json(args.json, results)
    if args.markdown:
        print("\n" + markdown_table(results))
    return results


if __name__ == "__main__":
    main()
