"""The ``stgs`` command: ``demo``, ``train``, ``eval``, ``predict``, ``ablate`` (also ``python -m stgs ...``)."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import torch


def _device(name: str) -> str:
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return name


def _finite(x):
    """NaN (a class never seen nor predicted) -> None, so that the JSON is strict."""
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, float) and x != x:
        return None
    return x


def demo(args) -> int:
    """Synthetic sequence -> a few minutes of training -> IoU / mIoU / STCV -> pictures."""
    from .config import STGSConfig
    from .data import SyntheticDataset
    from .train import evaluate, train
    from .viz import birds_eye, camera_mosaic, line_plot, occupancy_render, write_png

    out = args.out
    os.makedirs(out, exist_ok=True)
    device = _device(args.device)
    cfg = STGSConfig.preset("synthetic")
    torch.manual_seed(0)
    t0 = time.time()
    print(f"stgs demo: device {device}; building the synthetic world ({args.scenes} scenes x {args.frames} frames)")
    train_set = SyntheticDataset(cfg, "train", num_scenes=args.scenes, frames_per_scene=args.frames)
    val_set = SyntheticDataset(cfg, "val", num_scenes=1, frames_per_scene=max(cfg.num_frames + 2, 4))
    print(f"training for up to {args.minutes:.1f} min ({args.steps} steps at most)")
    result = train(cfg, train_set, args.steps, os.path.join(out, "checkpoints"), device=device,
                   max_seconds=args.minutes * 60, resume=False, progress=not args.quiet)
    model = result["model"]
    metrics = evaluate(model, val_set, device)
    preds = metrics.pop("predictions")
    summary = {k: v for k, v in metrics.items() if k != "per_scene"}
    summary["steps"] = result["step"]
    summary["final_loss"] = result["losses"][-1] if result["losses"] else None
    with open(os.path.join(out, "metrics.json"), "w") as fh:
        json.dump(_finite(summary), fh, indent=1)
    grid = model.grid
    item = val_set[len(val_set) - 1]
    write_png(os.path.join(out, "cameras.png"), camera_mosaic(item["images"][-1]))
    rows = []
    for i in range(max(0, len(val_set) - 3), len(val_set)):
        gt = val_set[i]["labels"]
        rows.append(torch.cat([occupancy_render(preds[i], grid), occupancy_render(gt, grid)], dim=1))
    write_png(os.path.join(out, "occupancy_pred_vs_gt.png"), torch.cat(rows, dim=0))
    write_png(os.path.join(out, "bev_pred_vs_gt.png"), torch.cat([birds_eye(preds[-1]), birds_eye(item["labels"])], 1))
    write_png(os.path.join(out, "loss.png"), line_plot(result["losses"]))
    print(f"done in {time.time() - t0:.0f} s: IoU {summary['iou']:.3f}, mIoU {summary['miou']:.3f}, "
          f"mSTCV {summary['mstcv']:.3f}; wrote {out}/cameras.png, occupancy_pred_vs_gt.png (prediction left, "
          f"ground truth right, 3 consecutive frames), bev_pred_vs_gt.png, loss.png, metrics.json")
    return 0


def train_cmd(args) -> int:
    from .data import SyntheticDataset
    from .train import train

    cfg = _config(args.config)
    if args.info:
        from .data import NuScenesOccupancy

        data = NuScenesOccupancy(cfg, args.info, args.data_root, occ_root=args.occ_root, train=True)
    else:
        data = SyntheticDataset(cfg, "train", num_scenes=args.scenes, frames_per_scene=args.frames)
    device = _device(args.device)
    distributed = int(os.environ.get("WORLD_SIZE", "1")) > 1
    if distributed:  # launched by torchrun
        import torch.distributed as dist

        local = int(os.environ.get("LOCAL_RANK", "0"))
        if device == "cuda":
            torch.cuda.set_device(local)
            device = f"cuda:{local}"
        dist.init_process_group("nccl" if device.startswith("cuda") else "gloo")
    try:
        result = train(cfg, data, args.steps, args.out, device=device, ckpt_every=args.ckpt_every,
                       batch_size=args.batch_size, progress=not args.quiet, stop_after=args.stop_after)
    finally:
        if distributed:
            dist.destroy_process_group()
    if not distributed or int(os.environ.get("RANK", "0")) == 0:
        print(f"trained {result['step']} steps; last loss {result['losses'][-1]:.4f}; checkpoint {args.out}/last.pt")
    return 0


def _config(name: str):
    from .config import STGSConfig

    return STGSConfig.from_json(name) if name.endswith(".json") else STGSConfig.preset(name)


def _dataset(config, args, single_frame: bool = False):
    """Validation data: nuScenes + SurroundOcc with ``--info``, else held-out synthetic scenes."""
    from .predict import single_frame_config

    cfg = single_frame_config(config) if single_frame else config
    if args.info:
        from .data import NuScenesOccupancy

        return NuScenesOccupancy(cfg, args.info, args.data_root, occ_root=args.occ_root, train=False,
                                 with_labels=not getattr(args, "no_labels", False))
    from .data import SyntheticDataset

    return SyntheticDataset(cfg, "val", num_scenes=args.scenes, frames_per_scene=args.frames)


def eval_cmd(args) -> int:
    from .streaming import load_checkpoint
    from .train import evaluate

    device = _device(args.device)
    config = None if args.config == "-" else _config(args.config)  # a checkpoint of another config is an error
    model, _ = load_checkpoint(args.checkpoint, config=config, map_location=device)
    m = evaluate(model.to(device), _dataset(model.config, args), device, progress=not args.quiet)
    m.pop("predictions")
    text = json.dumps(_finite({k: v for k, v in m.items() if k != "per_scene"}), indent=1)
    print(text)
    if args.json:
        with open(args.json, "w") as fh:
            fh.write(text + "\n")
    return 0


def predict_cmd(args) -> int:
    from .predict import predict
    from .streaming import load_checkpoint

    device = _device(args.device)
    model, _ = load_checkpoint(args.checkpoint, map_location=device)
    frames = _dataset(model.config, args, single_frame=True)
    res = predict(model, frames, args.out, device, save_logits=args.save_logits, pictures=args.pictures,
                  progress=not args.quiet, limit=args.limit)
    print(f"wrote {res['frames']} predictions under {args.out}/<scene>/<frame>.npz")
    if res["metrics"] is not None:
        m = res["metrics"]
        print(f"IoU {m['iou']:.3f}, mIoU {m['miou']:.3f}, mSTCV {m['mstcv']:.3f} (streaming, one frame at a time)")
        with open(os.path.join(args.out, "metrics.json"), "w") as fh:
            json.dump(_finite({k: v for k, v in m.items() if k != "per_scene"}), fh, indent=1)
    return 0


def ablate_cmd(args) -> int:
    from .ablate import run_ablation

    rows = args.rows.split(",") if args.rows else None
    run_ablation(args.out, rows, base=args.base, steps=args.steps, train_scenes=args.scenes,
                 val_scenes=args.val_scenes, frames=args.frames, device=_device(args.device),
                 seeds=[int(x) for x in args.seeds.split(",")], progress=not args.quiet)
    print(f"wrote {args.out}/ablation.md and ablation.json")
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="stgs", description="ST-GS: Gaussian splatting occupancy on Warp kernels")
    sub = p.add_subparsers(dest="command", required=True)
    d = sub.add_parser("demo", help="train a small ST-GS on a synthetic world and write pictures")
    d.add_argument("--out", default="stgs_demo")
    d.add_argument("--minutes", type=float, default=3.0)
    d.add_argument("--steps", type=int, default=400)
    d.add_argument("--scenes", type=int, default=2)
    d.add_argument("--frames", type=int, default=6)
    d.add_argument("--device", default="auto")
    d.add_argument("--quiet", action="store_true")
    d.set_defaults(fn=demo)
    t = sub.add_parser("train", help="train on the synthetic world, or on nuScenes + SurroundOcc with --info")
    t.add_argument("config", help="a preset name (nuscenes, synthetic, tiny) or a config .json")
    t.add_argument("--info", default=None, help="nuscenes_infos_train_sweeps_occ.pkl (else: synthetic scenes)")
    t.add_argument("--data-root", default="data/nuscenes", help="where the info file's image paths start")
    t.add_argument("--occ-root", default=None, help="where the info file's occ_path start (default: data-root)")
    t.add_argument("--out", default="stgs_run")
    t.add_argument("--steps", type=int, default=1000)
    t.add_argument("--ckpt-every", type=int, default=50)
    t.add_argument("--batch-size", type=int, default=1, help="clips per process and step (global = this x processes)")
    t.add_argument("--stop-after", type=int, default=None,
                   help="stop (with a checkpoint) after this many steps of this run, keeping the --steps schedule")
    t.add_argument("--quiet", action="store_true")
    t.add_argument("--scenes", type=int, default=4)
    t.add_argument("--frames", type=int, default=8)
    t.add_argument("--device", default="auto")
    t.set_defaults(fn=train_cmd)
    def data_args(q):
        q.add_argument("--info", default=None, help="nuscenes_infos_val_sweeps_occ.pkl (else: synthetic val scenes)")
        q.add_argument("--data-root", default="data/nuscenes", help="where the info file's image paths start")
        q.add_argument("--occ-root", default=None, help="where the info file's occ_path start (default: data-root)")
        q.add_argument("--scenes", type=int, default=1, help="synthetic validation scenes")
        q.add_argument("--frames", type=int, default=6, help="frames per synthetic scene")
        q.add_argument("--device", default="auto")
        q.add_argument("--quiet", action="store_true")

    e = sub.add_parser("eval", help="IoU / mIoU / STCV of a checkpoint on validation data")
    e.add_argument("config", help="the config the checkpoint must have been trained with (preset or .json; "
                                  "'-' to take the checkpoint's own)")
    e.add_argument("checkpoint")
    e.add_argument("--json", default=None, help="also write the metrics to this file")
    data_args(e)
    e.set_defaults(fn=eval_cmd)
    r = sub.add_parser("predict", help="streaming prediction over whole scenes, one .npz (and .png) per frame")
    r.add_argument("checkpoint")
    r.add_argument("--out", default="stgs_predictions")
    r.add_argument("--save-logits", action="store_true", help="also store float16 logits [18, X, Y, Z]")
    r.add_argument("--pictures", action="store_true", help="also write a ray-cast picture of every prediction")
    r.add_argument("--limit", type=int, default=None, help="stop after this many frames")
    r.add_argument("--no-labels", action="store_true", help="nuScenes without SurroundOcc labels (no metrics)")
    data_args(r)
    r.set_defaults(fn=predict_cmd)
    a = sub.add_parser("ablate", help="rerun the paper's ablation rows on the synthetic world")
    a.add_argument("--rows", default=None, help="comma list (default: all of stgs.ablate.ROWS)")
    a.add_argument("--base", default="synthetic")
    a.add_argument("--steps", type=int, default=200)
    a.add_argument("--scenes", type=int, default=8,
                   help="training scenes (with 2, a row memorises them: RESULTS.md run 4)")
    a.add_argument("--val-scenes", type=int, default=2, help="held-out scenes")
    a.add_argument("--frames", type=int, default=6)
    a.add_argument("--seeds", default="0", help="comma list of seeds; every row runs once per seed")
    a.add_argument("--out", default="stgs_ablation")
    a.add_argument("--device", default="auto")
    a.add_argument("--quiet", action="store_true")
    a.set_defaults(fn=ablate_cmd)
    args = p.parse_args(argv)
    return args.fn(args)


if __name__ == "__main__":
    sys.exit(main())
