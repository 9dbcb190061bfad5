"""Latency and peak memory of the whole ST-GS model per frame: inference and one training step.

    python benchmarks/model.py --preset synthetic            # CPU, or CUDA when present
    python benchmarks/model.py --preset nuscenes --device cuda --json benchmarks/results/model_cuda.json
    python benchmarks/model.py --preset nuscenes --device cuda --amp   # bfloat16 autocast, as training on CUDA
    python benchmarks/model.py --preset nuscenes --device cuda --amp both   # float32 and bfloat16 rows, one run
    python benchmarks/model.py --preset nuscenes --device cuda --backward-on-caller  # as `stgs train` steps
    python benchmarks/model.py --preset nuscenes --device cpu --set 'image_size=[64, 96]' --count-ops  # host work

Random images of the preset's size through the preset's encoder (nuscenes: ResNet-101-DCN + FPN, randomly
initialised; its DCN layers on this library's ``deform_conv2d``, ``--dcn torchvision`` on torchvision's, ``--dcn both``
one row each in one run), then the whole model
(Gaussian queries, GISA, self-encoding, GATF over the preset's tau frames, splatting every block).
Rows: ``clip`` = the model over a tau-frame clip (every frame encoded) and one training step on it;
``streaming frame`` = ``StreamingSTGS.step`` on a new frame with the cache full (one frame encoded: what a
car runs per frame). ``--backward-on-caller`` runs the training step's backward on the calling thread, as ``stgs
train`` does in one process, instead of on autograd's CUDA device thread (docs/cuda_graphs_and_compile.md).
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from stgs import STGS, STGSConfig
from stgs.streaming import StreamingSTGS
from stgs_kernels.testing import surround_lidar2img

from common import (
    backward_thread,
    backward_thread_argument,
    count_ops,
    device_name,
    measure,
    peak_extra_mb,
    plan_fields,
    print_op_counts,
    print_table,
    timed,
    with_graphed_ops,
    write_json,
)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="synthetic")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--repeats", type=int, default=None, help="timed runs (default 10 on CUDA, 3 on CPU)")
    p.add_argument("--encoder", default=None, help="override the preset's image encoder (e.g. resnet101)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=JSON",
                   help="override a config value, e.g. --set 'scale_range=[0.08, 0.64]' (repeatable)")
    p.add_argument("--amp", nargs="?", const="on", default="off", choices=["off", "on", "both"],
                   help="bfloat16 autocast around the torch layers (their outputs, and so the kernels' payloads, in "
                        "bfloat16); both: a float32 row and a bfloat16 one in one run (default: off)")
    p.add_argument("--dcn", default="stgs", choices=["stgs", "torchvision", "both"],
                   help="which op computes the DCN encoder's deformable convolutions (both: one row each, one run)")
    p.add_argument("--streaming-only", action="store_true",
                   help="time only the streaming frame (no clip, no training step: e.g. nuScenes size on a CPU)")
    p.add_argument("--fuse-norms", action="store_true",
                   help="the streaming frame with the frozen batch norms fused into their convolutions once "
                        "(stgs.model.encoder.fuse_frozen_norms, as stgs predict and eval run); implies "
                        "--streaming-only (a fused model trains other parameters)")
    p.add_argument("--profile", action="store_true",
                   help="then profile two streaming frames and two training steps (the last rows' precision and DCN) "
                        "and print where the time goes (torch.profiler)")
    p.add_argument("--graphed-ops", type=int, default=0, metavar="N",
                   help="also time every row with this library's ops replayed as CUDA graphs "
                        "(stgs_kernels.cuda_graphs(max_instances=N): N calls of one shape in flight per step)")
    p.add_argument("--channels-last", default="default", choices=["default", "on", "off"],
                   help="the ResNet encoder's activations channels last (on), contiguous (off), or as ResNetFPN "
                        "chooses by default (channels last on the CPU)")
    p.add_argument("--dcn-plan", action="append", default=[], metavar="FIELD=INT",
                   help="a DeformConvPlan field for every deformable convolution of the run, e.g. conv_products=1 "
                        "(stgs_kernels.deform_conv.override_deform_conv_plan; repeatable)")
    p.add_argument("--sample-plan", action="append", default=[], metavar="FIELD=INT",
                   help="a SamplePlan field for every multi-view sampling of the run, e.g. vector_backward=1 "
                        "(stgs_kernels.sampling.override_sample_plan; repeatable)")
    p.add_argument("--count-ops", action="store_true",
                   help="instead of timing, count the ops a streaming frame and a training step dispatch (the host's "
                        "work per op on a GPU), by file, and the ops on host values (host numbers made tensors, values "
                        "read back: on CUDA each waits for the GPU); on any device, e.g. --device cpu --set "
                        "'image_size=[64, 96]'")
    backward_thread_argument(p, "the training step's backward")
    p.add_argument("--json", default=None)
    args = p.parse_args()
    with backward_thread(args), _dcn_plan(p, args.dcn_plan), _sample_plan(p, args.sample_plan):
        run(p, args)


def _plan_override(p, flag: str, cls, override, items):
    """The ``flag`` fields (``FIELD=INT`` of the plan class ``cls``) as an ``override`` of every such plan made on
    this thread (a call's backward runs with its forward's plan, on whichever thread)."""
    try:
        return override(**plan_fields(cls, items))
    except ValueError as e:
        p.error(f"{flag}: {e}")


def _dcn_plan(p, items):
    from stgs_kernels.deform_conv import DeformConvPlan, override_deform_conv_plan

    return _plan_override(p, "--dcn-plan", DeformConvPlan, override_deform_conv_plan, items)


def _sample_plan(p, items):
    from stgs_kernels.sampling import SamplePlan, override_sample_plan

    return _plan_override(p, "--sample-plan", SamplePlan, override_sample_plan, items)


def run(p, args):
    """:func:`main`'s timed run of the parsed ``args`` (``p``: the parser, for its errors)."""
    device = torch.device(args.device)
    repeats = args.repeats or (10 if device.type == "cuda" else 3)
    cfg = STGSConfig.preset(args.preset)
    if args.encoder:
        cfg.encoder = args.encoder
    for item in args.set:
        key, _, value = item.partition("=")
        if not hasattr(cfg, key):
            p.error(f"unknown config key {key!r}")
        value = json.loads(value)
        setattr(cfg, key, tuple(value) if isinstance(value, list) else value)
    torch.manual_seed(0)
    model = STGS(cfg).to(device)
    if args.channels_last != "default":
        if not hasattr(model.encoder, "channels_last"):
            p.error(f"--channels-last: the {cfg.encoder} encoder has no layout option")
        model.encoder.channels_last = args.channels_last == "on"
    fused_norms = None
    if args.fuse_norms:
        from stgs.model.encoder import fuse_frozen_norms

        args.streaming_only = True
        fused_norms = fuse_frozen_norms(model.eval())
        print(f"{fused_norms} batch norms fused into their convolutions", flush=True)
    T, N, (H, W) = cfg.num_frames, cfg.num_cams, cfg.image_size
    poses = torch.eye(4).repeat(1, T, 1, 1)
    poses[0, :, 0, 3] = torch.arange(T, dtype=torch.float32) * 4.0
    batch = {"images": torch.rand(1, T, N, 3, H, W, device=device),
             "lidar2img": surround_lidar2img(1, N, (H, W)).float()[:, None].expand(1, T, N, 4, 4).contiguous()
             .to(device),
             "lidar2global": poses.to(device),
             "labels": torch.randint(0, cfg.num_classes, (1, *model.grid.shape), device=device)}

    amp_modes = {"off": [False], "on": [True], "both": [False, True]}[args.amp]
    use_amp = amp_modes[0]

    def autocast():
        return torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=use_amp)

    def infer():
        with torch.no_grad(), autocast():
            model(batch)

    def train_step():
        with autocast():
            out = model(batch)
        model.loss(out, batch)["total"].backward()

    model.eval()  # inference rows without dropout; the training row below in train mode
    stream = StreamingSTGS(model)
    frame = {"images": batch["images"][:, :1], "lidar2img": batch["lidar2img"][:, :1],
             "lidar2global": batch["lidar2global"][:, :1], "scene": ["bench"]}

    def stream_step():
        with autocast():
            stream.step(frame)

    from stgs.model.encoder import set_dcn_impl

    if args.count_ops:
        count_steps(args, stream, stream_step, train_step, model, T)
        return

    impls = ["stgs", "torchvision"] if args.dcn == "both" else [args.dcn]
    plain = {"infer": infer, "train_step": train_step, "stream_step": stream_step}
    graphed = {name: with_graphed_ops(fn, args.graphed_ops) for name, fn in plain.items()} if args.graphed_ops else {}
    dcn_layers = 0
    amp_rows, table = {}, []
    for use_amp in amp_modes:
        rows = {}
        for impl, calls in [(i, c) for i in impls for c in ([plain, graphed] if graphed else [plain])]:
            dcn_layers = set_dcn_impl(model, impl)
            if not dcn_layers and impl != impls[0]:
                continue  # no DCN layers: the other impl would time the same model again
            model.eval()
            stream.reset()  # a cache of the other precision is not reused
            for _ in range(T):
                calls["stream_step"]()  # fill the cache
            s_ms, s_all = timed(calls["stream_step"], device, repeats, warmup=1)
            s_mb = peak_extra_mb(calls["stream_step"], device)
            model.train()
            r = (measure(calls["infer"], calls["train_step"], device, repeats, warmup=1) if not args.streaming_only
                 else {"forward_ms": None, "forward_backward_ms": None, "forward_peak_extra_mb": None,
                       "forward_backward_peak_extra_mb": None})
            key = impl + (" graphed ops" if calls is graphed else "")
            rows[key] = {**r, "streaming_frame_ms": s_ms, "streaming_frame_all_ms": s_all,
                         "streaming_frame_peak_extra_mb": s_mb}
            tag = ((" (bf16)" if use_amp else "") + (f" (DCN: {impl})" if dcn_layers else "")
                   + (" (graphed ops)" if calls is graphed else ""))
            table += [("clip" + tag, r)] * (not args.streaming_only)
            table += [("streaming frame" + tag, {"forward_ms": s_ms, "forward_backward_ms": None,
                                                 "forward_peak_extra_mb": s_mb,
                                                 "forward_backward_peak_extra_mb": None})]
        amp_rows["bfloat16 autocast" if use_amp else "float32"] = rows
    first = next(iter(amp_rows.values()))
    results = {"device": device_name(device), "torch": torch.__version__, "date": time.strftime("%Y-%m-%d"),
               "preset": args.preset, "amp": {"off": False, "on": True, "both": "both"}[args.amp],
               "backward_on_caller": args.backward_on_caller, "channels_last": args.channels_last,
               "dcn_plan": args.dcn_plan, "sample_plan": args.sample_plan, "fused_norms": fused_norms,
               "config": cfg.to_dict(), **first[impls[0]],
               "dcn": impls[0] if dcn_layers else None, "dcn_rows": first if dcn_layers else {}}
    if args.amp == "both":
        results["amp_rows"] = amp_rows
    print(f"\nST-GS ({args.preset}, encoder {cfg.encoder}: K = {cfg.num_gaussians}, D = {cfg.embed_dims}, "
          f"{cfg.num_blocks} blocks, "
          f"tau = {T}, {N} cameras {H}x{W}) on {results['device']}, median of {repeats}; "
          "'fwd' = inference over a tau-frame clip (streaming encodes only the new frame), "
          "'fwd+bwd' = one training step"
          + (", its backward on the calling thread" if args.backward_on_caller else ""))
    print_table(table, width=40)
    write_json(args.json, results)
    if args.profile:
        stream.reset()
        for _ in range(T):
            stream_step()  # the cache full, as timed
        profile_steps(stream_step, device, what="streaming frames")
        if not args.streaming_only:
            profile_steps(train_step, device)


def count_steps(args, stream, stream_step, train_step, model, frames: int) -> None:
    """``--count-ops``: the ops of one streaming frame (its cache full) and of one training step (after one
    untimed step), printed and written to ``--json``."""
    model.eval()
    for _ in range(frames):
        stream_step()
    results = {"preset": args.preset, "device": args.device, "amp": args.amp, "set": args.set,
               "dcn_plan": args.dcn_plan, "sample_plan": args.sample_plan, "fuse_norms": args.fuse_norms,
               "streaming_frame": count_ops(stream_step)}
    print_op_counts("streaming frame", results["streaming_frame"])
    if not args.streaming_only:
        model.train()
        train_step()
        results["training_step"] = count_ops(train_step)
        print_op_counts("training step", results["training_step"])
    write_json(args.json, results)


def profile_steps(step, device, steps: int = 2, what: str = "training steps") -> None:
    """Print the ops and kernels of ``steps`` calls of ``step`` (training steps, or ``what``), sorted by GPU time
    (CPU time on the CPU), and the total GPU kernel time per call against the wall time."""
    from torch.profiler import ProfilerActivity, profile

    from common import kernel_ms, sync

    cuda = device.type == "cuda"
    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if cuda else [])
    step()
    sync(device)
    t0 = time.perf_counter()
    with profile(activities=activities) as prof:
        for _ in range(steps):
            step()
        sync(device)
    wall = (time.perf_counter() - t0) / steps * 1e3
    events = prof.key_averages()
    line = f"\n== profile of {steps} {what}: wall {wall:.1f} ms per call (profiler on)"
    if cuda:
        line += f", GPU kernels {kernel_ms(prof, steps):.1f} ms per call"
    print(line)
    print(events.table(sort_by="self_device_time_total" if cuda else "self_cpu_time_total", row_limit=40,
                       max_name_column_width=70))


if __name__ == "__main__":
    main()
