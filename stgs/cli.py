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
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ValueError(f"--device {name}: no CUDA GPU is available here (use --device cpu or auto)")
        index = name.partition(":")[2]
        if index and int(index) >= torch.cuda.device_count():
            raise ValueError(f"--device {name}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    return name


def _device_name(text: str) -> str:
    """argparse type of --device: auto, cpu, cuda or cuda:<index>."""
    kind, _, index = text.partition(":")
    if text in ("auto", "cpu", "cuda") or (kind == "cuda" and index.isdigit()):
        return text
    raise argparse.ArgumentTypeError(f"must be auto, cpu, cuda or cuda:<index>, got {text!r}")


def _integer(minimum: int):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be >= {minimum}, got {value}")
        return value
    parse.__name__ = f"integer >= {minimum}"
    return parse


def _positive_number(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a positive finite number, got {text!r}")
    return value


def _seeds(text: str) -> list:
    try:
        seeds = [int(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a comma list of integers, got {text!r}") from None
    if any(sd < 0 for sd in seeds):
        raise argparse.ArgumentTypeError(f"seeds must be >= 0, got {text!r}")
    return seeds


# the default demo's length: about 5 minutes of training on a 2-core CPU, the same run on any machine
DEMO_STEPS = 180
UNDEFINED = "undefined (no frame pair of a scene had an occupied voxel predicted)"


def _in_words(metrics: dict) -> dict:
    """Metrics for printing and JSON: a NaN (a class neither labelled nor predicted, an STCV with nothing
    predicted) becomes a sentence instead of ``nan`` / ``null``."""
    def word(key, v):
        if isinstance(v, dict):
            return {k: word(k, x) for k, x in v.items()}
        if isinstance(v, float) and v != v:
            return UNDEFINED if "stcv" in key else "undefined (neither labelled nor predicted)"
        return v
    return {k: word(k, v) for k, v in metrics.items()}


def _number_or_words(v) -> str:
    return f"{v:.3f}" if isinstance(v, float) else v


def compile_first(device: str) -> None:
    """Build the Warp kernels before the work that uses them, saying so (once per machine, then cached)."""
    from stgs_kernels import compile_kernels
    from stgs_kernels._warp import kernel_cache_dir

    print(f"preparing the Warp kernels for {device} (compiled once per machine into {kernel_cache_dir()}, "
          "loaded from there afterwards) ...", end=" ", flush=True)
    print(f"{compile_kernels(device):.0f} s", flush=True)


def demo(args) -> int:
    """Synthetic sequence -> ``--steps`` steps of training -> IoU / mIoU / STCV -> pictures."""
    from .config import STGSConfig
    from .data import SyntheticDataset
    from .train import evaluate, train
    from .viz import birds_eye_figure, camera_figure, loss_plot, prediction_figure, save

    out = args.out
    device = _device(args.device)  # before the folder is made: a bad device leaves nothing behind
    settings = _demo_settings(args, device)
    done = _finished_demo(out, settings)
    if done is not None and not args.fresh:
        print(f"stgs demo: {out} holds a finished run with these settings; its results (--fresh trains again):")
        print(f"IoU {_number_or_words(done['iou'])}, mIoU {_number_or_words(done['miou'])}, "
              f"mSTCV {_number_or_words(done['mstcv'])} after {done['steps']} steps; pictures in {out}/")
        return 0
    os.makedirs(out, exist_ok=True)
    cfg = STGSConfig.preset("demo")
    print(f"stgs demo: device {device}, seed {args.seed}")
    compile_first(device)
    t0 = time.time()
    print(f"building the synthetic world ({args.scenes} scenes x {args.frames} frames)")
    train_set = SyntheticDataset(cfg, "train", num_scenes=args.scenes, frames_per_scene=args.frames)
    val_set = SyntheticDataset(cfg, "val", num_scenes=1, frames_per_scene=max(cfg.num_frames + 2, 4))
    t_train = time.time()
    print(f"training {args.steps} steps" + (f" (at most {args.max_minutes:g} min)" if args.max_minutes else ""))
    result = train(cfg, train_set, args.steps, os.path.join(out, "checkpoints"), device=device,
                   max_seconds=args.max_minutes * 60 if args.max_minutes else None, resume=False,
                   progress=not args.quiet, seed=args.seed)
    train_seconds = time.time() - t_train
    model = result["model"]
    metrics = evaluate(model, val_set, device, progress=not args.quiet)
    preds = metrics.pop("predictions")
    summary = _in_words({k: v for k, v in metrics.items() if k != "per_scene"})
    summary.update(steps=result["step"], seed=args.seed, train_seconds=round(train_seconds, 1),
                   final_loss=result["losses"][-1])
    grid = model.grid
    item = val_set[len(val_set) - 1]
    save(os.path.join(out, "cameras.png"),
         camera_figure(item["images"][-1], val_set.worlds[0].camera_names(),
                       title="the surround cameras, last held-out frame"))
    last = range(max(0, len(val_set) - 3), len(val_set))
    save(os.path.join(out, "occupancy_pred_vs_gt.png"),
         prediction_figure([(preds[i], val_set[i]["labels"]) for i in last], grid,
                           [f"frame {val_set[i]['frame']}" for i in last],
                           title=f"held-out scene after {result['step']} training steps"))
    save(os.path.join(out, "bev_pred_vs_gt.png"),
         birds_eye_figure(preds[-1], item["labels"], title=f"bird's-eye view, frame {item['frame']}"))
    save(os.path.join(out, "loss.png"), loss_plot(result["losses"]))
    # written last, with the settings: a later demo with the same ones reuses this run (all its files exist)
    with open(os.path.join(out, "metrics.json"), "w") as fh:
        json.dump({**summary, "settings": settings}, fh, indent=1)
    occupied = sum(int((p != cfg.num_classes - 1).sum()) for p in preds)
    print(f"done in {time.time() - t0:.0f} s ({train_seconds:.0f} s of training, {result['step']} steps): "
          f"IoU {_number_or_words(summary['iou'])}, mIoU {_number_or_words(summary['miou'])}, "
          f"mSTCV {_number_or_words(summary['mstcv'])}")
    print(f"wrote {out}/cameras.png, occupancy_pred_vs_gt.png (prediction and ground truth, 3 consecutive "
          "frames), bev_pred_vs_gt.png, loss.png, metrics.json")
    if occupied == 0:
        print(f"the model has not learned yet: after {result['step']} steps it predicts every voxel empty; "
              f"train it longer, e.g. stgs demo --steps {2 * max(result['step'], DEMO_STEPS)}")
    return 0


DEMO_FILES = ("cameras.png", "occupancy_pred_vs_gt.png", "bev_pred_vs_gt.png", "loss.png",
              os.path.join("checkpoints", "last.pt"))


def _demo_settings(args, device) -> dict:
    """What a demo's figures depend on (the README's promise: steps, seed and threads, on one device type)."""
    from . import __version__

    return {"steps": args.steps, "max_minutes": args.max_minutes or 0, "scenes": args.scenes, "frames": args.frames,
            "seed": args.seed, "device": torch.device(device).type, "threads": torch.get_num_threads(),
            "version": __version__}


def _finished_demo(out: str, settings: dict):
    """The metrics of a finished demo in ``out`` made with ``settings`` (every file written), else None."""
    try:
        with open(os.path.join(out, "metrics.json")) as fh:
            done = json.load(fh)
    except (OSError, ValueError):
        return None
    if not isinstance(done, dict) or done.get("settings") != settings:
        return None
    if not all(os.path.isfile(os.path.join(out, f)) for f in DEMO_FILES):
        return None
    return done


def train_cmd(args) -> int:
    """``stgs train``: train on the synthetic world or nuScenes; returns the exit status."""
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
                       batch_size=args.batch_size, progress=not args.quiet, stop_after=args.stop_after,
                       seed=args.seed)
    finally:
        if distributed:
            dist.destroy_process_group()
    if not distributed or int(os.environ.get("RANK", "0")) == 0:
        print(f"trained {result['step']} steps; last loss {result['losses'][-1]:.4f}; checkpoint {args.out}/last.pt")
    return 0


def _config(name: str):
    from .config import STGSConfig

    if name.endswith((".json", ".yaml", ".yml")) and not os.path.exists(name):
        shipped = ", ".join(_shipped_configs()) or "examples"
        raise FileNotFoundError(f"config: no file {name}; give a preset (nuscenes, synthetic, demo, tiny) or a config "
                                f"file (the repository's configs/ holds {shipped})")
    if name.endswith(".json"):
        return STGSConfig.from_json(name)
    if name.endswith((".yaml", ".yml")):
        return STGSConfig.from_yaml(name)
    return STGSConfig.preset(name)


def _shipped_configs() -> list:
    """The config files in the repository's ``configs/`` (none in an installed package without it)."""
    here = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "configs")
    return sorted(f"configs/{f}" for f in os.listdir(here) if f.endswith((".json", ".yaml"))) \
        if os.path.isdir(here) else []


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
    """``stgs eval``: the metrics of a checkpoint on a split; returns the exit status."""
    from .streaming import load_checkpoint
    from .train import evaluate

    device = _device(args.device)
    config = None if args.config == "-" else _config(args.config)  # a checkpoint of another config is an error
    model, state = load_checkpoint(args.checkpoint, config=config, map_location=device)
    _fuse_for_inference(model)
    m = evaluate(model.to(device), _dataset(model.config, args), device, progress=not args.quiet)
    m.pop("predictions")
    text = json.dumps(_in_words({k: v for k, v in m.items() if k != "per_scene"}), indent=1)
    print(text)
    _hint_if_untrained(m, state)
    if args.json:
        with open(args.json, "w") as fh:
            fh.write(text + "\n")
    return 0


def _fuse_for_inference(model) -> None:
    """A loaded model that only infers: its encoder's frozen batch norms fused into their convolutions once (the
    same outputs to the bit, fewer ops a frame)."""
    from .model.encoder import fuse_frozen_norms

    fuse_frozen_norms(model.eval())


def predict_cmd(args) -> int:
    """``stgs predict``: occupancy of a checkpoint for some frames (and pictures); returns the exit status."""
    from .predict import predict
    from .streaming import load_checkpoint

    device = _device(args.device)
    model, state = load_checkpoint(args.checkpoint, map_location=device)
    _fuse_for_inference(model)
    frames = _dataset(model.config, args, single_frame=True)
    res = predict(model, frames, args.out, device, save_logits=args.save_logits, pictures=args.pictures,
                  progress=not args.quiet, limit=args.limit)
    print(f"wrote {res['frames']} predictions under {args.out}/<scene>/<frame>.npz")
    if res["metrics"] is not None:
        m = res["metrics"]
        w = _in_words({k: v for k, v in m.items() if k != "per_scene"})
        print(f"IoU {_number_or_words(w['iou'])}, mIoU {_number_or_words(w['miou'])}, "
              f"mSTCV {_number_or_words(w['mstcv'])} (streaming, one frame at a time)")
        with open(os.path.join(args.out, "metrics.json"), "w") as fh:
            json.dump(w, fh, indent=1)
        _hint_if_untrained(m, state)
    return 0


def _hint_if_untrained(metrics: dict, state: dict) -> None:
    """A line on stderr where the metrics say nothing was predicted (IoU and mIoU 0), with the checkpoint's step."""
    if metrics.get("iou") == 0 and metrics.get("miou") == 0:
        steps = state.get("step") if isinstance(state, dict) else None
        trained = f"it was trained {steps} steps" if isinstance(steps, int) else "its training step is not recorded"
        print(f"stgs: note: IoU and mIoU are 0, no voxel was predicted occupied: is the checkpoint trained? "
              f"({trained}; `stgs demo` trains one in about 10 minutes on a CPU)", file=sys.stderr)


def ablate_cmd(args) -> int:
    """``stgs ablate``: train and evaluate the ablation rows, then write their table; returns the exit status."""
    from .ablate import run_ablation

    rows = args.rows.split(",") if args.rows else None
    run_ablation(args.out, rows, base=args.base, steps=args.steps, train_scenes=args.scenes,
                 val_scenes=args.val_scenes, frames=args.frames, device=_device(args.device),
                 seeds=args.seeds, progress=not args.quiet)
    print(f"wrote {args.out}/ablation.md and ablation.json")
    return 0


class _DefaultsFormatter(argparse.HelpFormatter):
    """Help that ends each option with its default, unless the option's own text states it or it has none."""

    def _get_help_string(self, action):
        text = action.help or ""
        default = action.default
        if ("default" in text or default in (None, False, argparse.SUPPRESS) or not action.option_strings
                or text == argparse.SUPPRESS):
            return text
        return f"{text} (default: {default})" if text else f"default: {default}"


class _Parser(argparse.ArgumentParser):
    """argparse, but a bad argument is one line on stderr (and exit status 2), not the usage block, and ``--help``
    states every option's default."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", _DefaultsFormatter)
        super().__init__(*args, **kwargs)

    def add_argument(self, *args, **kwargs):
        if kwargs.get("help") is None and kwargs.get("default") not in (None, False, argparse.SUPPRESS):
            kwargs["help"] = "default: %(default)s"  # an option without a text still shows its default
        return super().add_argument(*args, **kwargs)

    def error(self, message):
        self.exit(2, f"stgs: error: {message} (see {self.prog} --help)\n")


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="stgs", description="ST-GS: Gaussian splatting occupancy on Warp kernels")
    p.add_argument("--debug", action="store_true", help="show the full traceback of an error")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    positive, natural = _integer(1), _integer(0)

    def common(q, seed: bool = False):
        q.add_argument("--device", default="auto", type=_device_name, help="auto (default), cpu, cuda or cuda:<i>")
        q.add_argument("--quiet", action="store_true", help="no progress bars")
        q.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help=argparse.SUPPRESS)
        if seed:
            q.add_argument("--seed", type=natural, default=0,
                           help="initial weights and data order (default 0): the same command gives the same run")

    d = sub.add_parser("demo", help="train a small ST-GS on a synthetic world and write pictures")
    d.add_argument("--out", default="stgs_demo")
    d.add_argument("--steps", type=positive, default=DEMO_STEPS, help=f"training steps (default {DEMO_STEPS})")
    d.add_argument("--max-minutes", type=_positive_number, default=None,
                   help="stop training early (with a warning) once this much time is spent; off by default")
    d.add_argument("--scenes", type=positive, default=2)
    d.add_argument("--frames", type=_integer(2), default=6)
    d.add_argument("--fresh", action="store_true",
                   help="train again even where --out holds a finished run with the same settings (reused otherwise)")
    common(d, seed=True)
    d.set_defaults(fn=demo)
    t = sub.add_parser("train", help="train on the synthetic world, or on nuScenes + SurroundOcc with --info")
    t.add_argument("config", help="a preset name (nuscenes, synthetic, demo, tiny) or a config .json")
    t.add_argument("--info", default=None, help="nuscenes_infos_train_sweeps_occ.pkl (else: synthetic scenes)")
    t.add_argument("--data-root", default="data/nuscenes", help="where the info file's image paths start")
    t.add_argument("--occ-root", default=None, help="where the info file's occ_path start (default: data-root)")
    t.add_argument("--out", default="stgs_run")
    t.add_argument("--steps", type=positive, default=1000)
    t.add_argument("--ckpt-every", type=positive, default=50)
    t.add_argument("--batch-size", type=positive, default=1,
                   help="clips per process and step (global = this x processes)")
    t.add_argument("--stop-after", type=positive, default=None,
                   help="stop (with a checkpoint) after this many steps of this run, keeping the --steps schedule")
    t.add_argument("--scenes", type=positive, default=4)
    t.add_argument("--frames", type=_integer(2), default=8)
    common(t, seed=True)
    t.set_defaults(fn=train_cmd)

    def data_args(q):
        q.add_argument("--info", default=None, help="nuscenes_infos_val_sweeps_occ.pkl (else: synthetic val scenes)")
        q.add_argument("--data-root", default="data/nuscenes", help="where the info file's image paths start")
        q.add_argument("--occ-root", default=None, help="where the info file's occ_path start (default: data-root)")
        q.add_argument("--scenes", type=positive, default=1, help="synthetic validation scenes")
        q.add_argument("--frames", type=_integer(2), default=6, help="frames per synthetic scene")
        common(q)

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
    r.add_argument("--limit", type=positive, default=None, help="stop after this many frames")
    r.add_argument("--no-labels", action="store_true", help="nuScenes without SurroundOcc labels (no metrics)")
    data_args(r)
    r.set_defaults(fn=predict_cmd)
    a = sub.add_parser("ablate", help="rerun the paper's ablation rows on the synthetic world")
    a.add_argument("--rows", default=None, help="comma list (default: all of stgs.ablate.ROWS)")
    a.add_argument("--base", default="synthetic")
    a.add_argument("--steps", type=positive, default=200)
    a.add_argument("--scenes", type=positive, default=8, help="training scenes")
    a.add_argument("--val-scenes", type=positive, default=2, help="held-out scenes")
    a.add_argument("--frames", type=_integer(2), default=6)
    a.add_argument("--seeds", type=_seeds, default=[0], help="comma list of seeds; every row runs once per seed")
    a.add_argument("--out", default="stgs_ablation")
    common(a)
    a.set_defaults(fn=ablate_cmd)
    return p


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP (a cluster scheduler's notice, a closed terminal) taken as Ctrl-C is: a running training
    saves its checkpoint on the way out."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


def _terminated(signum, frame):
    raise Terminated(signum)


def _terminate_like_interrupt():
    """Install :func:`_terminated` for SIGTERM and SIGHUP (where the platform has them, from the main thread);
    returns the handlers it replaced."""
    import signal

    replaced = {}
    for name in ("SIGTERM", "SIGHUP"):
        sig = getattr(signal, name, None)
        if sig is not None:
            try:
                replaced[sig] = signal.signal(sig, _terminated)
            except ValueError:  # not the main thread: the caller keeps its own handling
                pass
    return replaced


# what a user's mistake raises: one line on stderr and exit status 2; anything else is a failed run (1)
_USER_ERRORS = (ValueError, TypeError, OSError)  # OSError: a path the user gave (a file as --out, a full disk, ...)


def main(argv=None) -> int:
    """Run the command line; returns the exit status (0 done, 1 failed run, 2 bad input, 130 interrupted, 143 / 129
    terminated by SIGTERM / SIGHUP, which a training takes as Ctrl-C: its checkpoint is saved).

    Errors end as one line ``stgs: error: ...`` on stderr; ``--debug`` shows the traceback instead."""
    p = _parser()
    args = p.parse_args(argv)  # bad arguments: one line and status 2
    debug = getattr(args, "debug", False)
    from stgs_kernels import quiet_warp

    quiet_warp(verbose=debug)  # Warp's banner only with --debug, its missing-driver warning too
    replaced = _terminate_like_interrupt()
    try:
        return args.fn(args)
    except Terminated as e:
        import signal

        print(f"stgs: terminated by {signal.Signals(e.signum).name}", file=sys.stderr)
        return 128 + e.signum
    except KeyboardInterrupt:
        print("stgs: interrupted", file=sys.stderr)
        return 130
    except _USER_ERRORS as e:
        if debug:
            raise
        print(f"stgs: error: {e}", file=sys.stderr)
        return 2
    except Exception as e:  # a failed run: say what and where the traceback is
        if debug:
            raise
        print(f"stgs: error: {type(e).__name__}: {e} (run again with --debug for the traceback)", file=sys.stderr)
        return 1
    finally:
        import signal

        for sig, handler in replaced.items():
            signal.signal(sig, handler)


if __name__ == "__main__":
    sys.exit(main())
