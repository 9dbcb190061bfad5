"""What the ``daf`` row's forward cannot get under: the reads of its bilinear taps, timed alone.

    python benchmarks/floors.py [--device cuda] [--repeats 20] [--small] [--json floors.json]

The deformable aggregation forward (``peers.py``'s ``daf`` row: 25,600 x 13 points, 6 cameras, 4 levels x 128
channels, locations given) reads, for every visible (sample, level), the 4 bilinear taps of all C channels and
adds them, weighted, into its point's output row. On the same inputs, in one process, this script times:

  op       the forward (no grad) of ``compat.sparse4d``'s ``DeformableAggregationFunction``, what ``peers.py``
           times: each sample located, its taps and weights computed, in the kernel;
  taps     a kernel handed every visible (sample, level)'s 4 tap rows and bilinear weights, precomputed: the
           same weighted sums of the same reads and nothing else, one thread per (row, 4 neighbouring
           channels) as the op's CUDA layout (a tap is one 16-byte load);
  reads    the same loads summed unweighted (the tap rows alone, no weights read);
  unique   ``index_select`` of the distinct tap rows, each read once (and written once): the feature traffic
           of a design that reads every tap once and shares it among its samples, before any cost of
           finding who shares it; and ``torch.unique`` of the tap rows' keys, one such cost.

and the counts behind them: visible (sample, level) entries, tap reads, distinct taps, bytes read. The tables
of the ``taps`` and ``reads`` kernels are built once, outside the timing; their sums are checked against the op.
"""

from __future__ import annotations

import argparse
import time

import torch
import warp as wp

from stgs_kernels import _warp
from stgs_kernels.compat.sparse4d import DeformableAggregationFunction

from common import device_name, repeats_of, run_arguments, timed, write_json
from peers import ROWS, sampling_inputs, torch_projection


def _taps_kernel(weighted: bool):
    def taps(
        feats: wp.array2d(dtype=wp.vec4),
        tap: wp.array2d(dtype=wp.int32),
        tap_weight: wp.array2d(dtype=wp.float32),
        weight_row: wp.array(dtype=wp.int32),
        weights: wp.array2d(dtype=wp.float32),
        row_start: wp.array(dtype=wp.int32),
        group_vectors: int,
        out: wp.array2d(dtype=wp.vec4),
    ):
        """out[q, t] = sum over q's entries e of weights[weight_row[e], g(t)] * sum_k tap_weight[e, k] *
        feats[tap[e, k], t] (``weighted``), else of sum_k feats[tap[e, k], t]; taps < 0 read nothing."""
        tid = wp.tid()
        vectors = out.shape[1]
        q = tid / vectors
        t = tid - q * vectors
        g = t / group_vectors
        acc = wp.vec4(0.0)
        for e in range(row_start[q], row_start[q + 1]):
            v = wp.vec4(0.0)
            for k in range(4):
                j = tap[e, k]
                if j >= 0:
                    if wp.static(weighted):
                        v += tap_weight[e, k] * feats[j, t]
                    else:
                        v += feats[j, t]
            if wp.static(weighted):
                acc += weights[weight_row[e], g] * v
            else:
                acc += v
        out[q, t] = acc

    return wp.kernel(taps, enable_backward=False, name="floor_taps" if weighted else "floor_reads")


taps_kernel = _taps_kernel(True)
reads_kernel = _taps_kernel(False)


def tap_tables(feat, table, start, locs, weights):
    """The flat tables of every visible (sample, level), in (row, camera, level) order:
    ``tap [E, 4]`` int32 rows of ``feat`` viewed ``[B * N * S, C]`` (-1 outside the level), ``tap_weight [E, 4]``
    the bilinear weights, ``weight_row [E]`` int32 rows of ``weights`` viewed ``[R * N * L, G]``, and
    ``keep [R, N, L]`` which (row, camera, level) they are (for :func:`row_starts`). Inputs as Sparse4D's op
    takes them: ``feat [B, N, S, C]``, ``locs [B, R, N, 2]`` normalised, ``weights [B, R, N, L, G]``, B = 1; a
    row is one point (Sparse4D's output row)."""
    B, N, S, C = feat.shape
    R = locs.shape[1]
    L = table.shape[0]
    x, y = locs[0, ..., 0], locs[0, ..., 1]  # [R, N]
    visible = torch.isfinite(x) & torch.isfinite(y) & (x > 0) & (x < 1) & (y > 0) & (y < 1)
    taps, bws = [], []
    for level in range(L):
        h, w = int(table[level, 0]), int(table[level, 1])
        him, wim = y * h - 0.5, x * w - 0.5
        h0, w0 = torch.floor(him), torch.floor(wim)
        lh, lw = him - h0, wim - w0
        h0, w0 = h0.long(), w0.long()
        base = torch.arange(N, device=feat.device)[None, :] * S + int(start[level])
        corners = []
        for dh, dw in ((0, 0), (0, 1), (1, 0), (1, 1)):
            hh, ww = h0 + dh, w0 + dw
            inside = (hh >= 0) & (hh < h) & (ww >= 0) & (ww < w)
            corners.append(torch.where(inside, base + hh.clamp(0, h - 1) * w + ww.clamp(0, w - 1), -1))
        taps.append(torch.stack(corners, -1))  # [R, N, 4]
        bws.append(torch.stack([(1 - lh) * (1 - lw), (1 - lh) * lw, lh * (1 - lw), lh * lw], -1))
    tap = torch.stack(taps, 2)  # [R, N, L, 4]
    bw = torch.stack(bws, 2)
    flat_row = torch.arange(R * N * L, device=feat.device, dtype=torch.int32).reshape(R, N, L)
    keep = visible[..., None].expand(R, N, L)
    return tap[keep].int().contiguous(), bw[keep].float().contiguous(), flat_row[keep].contiguous(), keep


def row_starts(keep, rows):
    """``[rows + 1]`` int32 first entry of each row, from ``keep [rows, N, L]``."""
    per_row = keep.reshape(rows, -1).sum(1)
    return torch.cat([per_row.new_zeros(1), per_row.cumsum(0)]).int()


def floor_sums(kernel, feat, tap, bw, weight_row, weights, row_start, rows, groups, out=None):
    """``[rows, C]`` float32: the ``taps`` (or ``reads``) kernel's sums (into ``out`` where given; the kernel
    stores every element)."""
    C = feat.shape[-1]
    if out is None:
        out = torch.empty(rows, C, dtype=torch.float32, device=feat.device)
    flat_w = weights.reshape(-1, groups)
    _warp.launch(kernel, rows * (C // 4), [feat.reshape(-1, C), tap, bw, weight_row, flat_w, row_start,
                                           C // groups // 4, out], like=out)
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    run_arguments(p)
    args = p.parse_args(argv)
    device = torch.device(args.device)
    repeats = repeats_of(args, device)
    w = ROWS["daf"][1]
    Q = max(w["Q"] // 100, 64) if args.small else w["Q"]
    feat, table, start, pts, cams, weights, image = sampling_inputs(Q, w["P"], w["C"], device, args.small)
    feat, weights = feat.detach(), weights.detach()
    P, N, L, G = weights.shape[2:]
    C = feat.shape[-1]
    if C % (4 * G):
        raise SystemExit(f"the floor kernels read 4 channels of one group a thread: C = {C}, G = {G}")
    with torch.no_grad():
        uv, _ = torch_projection(pts, cams, image)
    locs = uv.contiguous()
    daf_weights = weights.reshape(1, Q * P, N, L, G).contiguous()
    tap, bw, weight_row, keep = tap_tables(feat, table, start, locs, daf_weights)
    R = Q * P  # Sparse4D's rows are the points: each sums its cameras and levels
    row_start = row_starts(keep, R)

    def op():
        with torch.no_grad():
            return DeformableAggregationFunction.apply(feat, table, start, locs, daf_weights)

    def floor(kernel):
        return lambda: floor_sums(kernel, feat, tap, bw, weight_row, daf_weights, row_start, R, G)

    want = op().reshape(R, C)
    got = floor(taps_kernel)()
    agree = float((got - want).abs().max() / want.abs().max().clamp_min(1e-30))
    flat = feat.reshape(-1, C)
    live = tap[tap >= 0]
    distinct = torch.unique(live)
    counts = {"Q": Q, "P": P, "cameras": N, "levels": L, "channels": C, "groups": G,
              "entries": int(tap.shape[0]), "tap_reads": int(live.numel()), "distinct_taps": int(distinct.numel()),
              "tap_bytes": int(live.numel()) * C * feat.element_size(),
              "distinct_bytes": int(distinct.numel()) * C * feat.element_size()}
    impls = {"op": op, "taps": floor(taps_kernel), "reads": floor(reads_kernel),
             "unique: index_select of the distinct taps": lambda: flat.index_select(0, distinct),
             "unique: torch.unique of the tap rows": lambda: torch.unique(live)}
    results = {"device": device_name(device), "torch": torch.__version__, "warp": wp.config.version,
               "date": time.strftime("%Y-%m-%d"), "repeats": repeats, "small": args.small, "counts": counts,
               "taps_vs_op": agree, "ms": {}}
    print(f"daf forward floors on {results['device']} (torch {results['torch']}, warp {results['warp']}), "
          f"medians of {repeats}")
    print("  " + ", ".join(f"{k} {v:,}" for k, v in counts.items()))
    print(f"  taps kernel vs the op: max |diff| / max |op| = {agree:.1e}")
    for name, fn in impls.items():
        ms, _ = timed(fn, device, repeats, warmup=3)
        results["ms"][name] = ms
        print(f"  {name:<44} {ms:9.3f} ms")
    write_json(args.json, results)
    return results


if __name__ == "__main__":
    main()
