"""``benchmarks/peers.py`` rows with one of our internal switches set otherwise: the A/Bs that pick a default.

    python benchmarks/variants.py VARIANT [peers.py arguments]     # e.g. gather_chunk=128 --rows daf --json x.json

One process per variant (each switch is set before the first call, so kernels and recorded launches see it).
Variants (``default`` sets nothing):
  gather_chunk=N    sorted tap slots per chunk of the sampling's gathered feature gradient (its plan's)
  gather_max_tiles=N  the splat's gathering forward bins Gaussians meeting up to N tiles, whatever K (its plan's
                    ``max_tiles`` instead of ``splat.plan.gather_max_tiles``' bound; larger ones are scattered on top)
  geometry_loop     the sampling backward's geometry kernel looping over each lane's share of a group's channels
                    instead of giving each lane one channel of every group
  point_slices=N    at most N threads (forward) / blocks (backward) per sampling query row instead of one per point
  rows_unordered    the sampling takes its query rows as they come, not in ``query_order``'s spatial order
                    (its plan's ``order_min_rows`` out of reach; ``sample_multiview``, the ``daf_proj`` row)
  splat_two_pass    the splat backward without ``splat/backward_kernels.py``'s one pass: on CUDA in two passes
                    (geometry, then the feature gradient), on the CPU the geometry kernel adding the feature
                    gradient per voxel
  splat_chunk=N     voxels per work item of the splat's scattering passes and backward (its plan's ``chunk_size``)
  backward_max_registers=N  the splat's one-pass backward kernels compiled with at most N registers a thread
                    (``cuda_max_registers``) instead of as many as the compiler takes
  finish_per_voxel  the probabilistic splat's finishing kernel with a thread per voxel (all its channels) on CUDA
                    too, instead of a thread per voxel and channel
  strided_forward   the sampling forward reading 4 channels strided by C / 4 a thread on CUDA, instead of
                    4 neighbouring channels as one 4-vector
  strided_feature_grad  the same for the sampling's gathered feature gradient (its gradient rows and sums)
  gemm_blocks_per_sm=N  the sparse conv's GEMM launches start N blocks per multiprocessor (``ConvPlan.blocks_per_sm``)
  gemm_tiles        the sparse conv's products by the tile GEMMs (``gemm_kernels``) on CUDA too, instead of
                    ``pair_rows_kernels``' thread per 8 pairs and 8 channels
  half_tiles        the sparse conv's half features read as stored, their products by the tile GEMMs on tensor
                    cores (``ConvPlan.half_products``), instead of computed with in float32
  vector_backward   the sampling backward's geometry in the forward's vector layout, a warp per point summing by
                    shuffles (``SamplePlan.vector_backward``), the feature gradient still gathered;
                    ``vector_backward=scatter``: with the feature gradient by vector atomics in the same pass
To time an earlier tree in the same session, put its package first on ``PYTHONPATH``
(``git archive <commit> stgs_kernels | tar -x -C DIR``, then ``PYTHONPATH=DIR python benchmarks/variants.py default
...``): this script and ``peers.py`` use only the public ops.
"""

from __future__ import annotations

import sys


def _int_arg(name: str, value: str | None) -> int:
    try:
        n = int(value)
    except (TypeError, ValueError):
        raise ValueError(f"variant {name} takes a positive integer, as in {name}=64") from None
    if n < 1:
        raise ValueError(f"variant {name} takes a positive integer, got {n}")
    return n


def _entered(block):
    """``block`` (a plan override) entered on this thread; returns the function that leaves it."""
    block.__enter__()
    return lambda: block.__exit__(None, None, None)


def _splat_plan(**fields):
    """Every splat plan made from now on takes ``fields`` (``stgs_kernels.splat.override_plan``)."""
    from stgs_kernels.splat import override_plan

    return _entered(override_plan(**fields))


def _sample_override(**fields):
    from stgs_kernels.sampling import override_sample_plan

    return override_sample_plan(**fields)


def _conv_override(**fields):
    from stgs_kernels.sparse_conv import override_conv_plan

    return override_conv_plan(**fields)


def apply(variant: str):
    """Set the switch ``variant`` names; returns a function that restores what it replaced."""
    name, _, value = variant.partition("=")
    if name == "default":
        return lambda: None
    if name == "gather_chunk":
        return _entered(_sample_override(gather_chunk=_int_arg(name, value)))
    if name == "gather_max_tiles":
        return _splat_plan(max_tiles=_int_arg(name, value))
    if name == "geometry_loop":
        return _entered(_sample_override(lane_channels=False))
    if name == "point_slices":
        return _entered(_sample_override(point_slices=_int_arg(name, value)))
    if name == "rows_unordered":
        return _entered(_sample_override(order_min_rows=1 << 62))
    if name == "splat_two_pass":
        return _splat_plan(wide_backward=False)
    if name == "splat_chunk":
        return _splat_plan(chunk_size=_int_arg(name, value))
    if name == "backward_max_registers":
        from stgs_kernels.splat import backward_kernels

        n, old = _int_arg(name, value), dict(backward_kernels.ROW_KERNELS)
        capped = {w: backward_kernels._splat_backward_rows_kernel(w, f"{k.key}_max{n}", max_registers=n)
                  for w, k in old.items()}
        backward_kernels.register_row_kernels(capped.values())
        backward_kernels.ROW_KERNELS.update(capped)
        return lambda: backward_kernels.ROW_KERNELS.update(old)
    if name == "finish_per_voxel":
        return _splat_plan(row_channels=0)
    if name == "strided_forward":
        return _entered(_sample_override(vector_forward=False))
    if name == "strided_feature_grad":
        return _entered(_sample_override(vector_feature_grad=False))
    if name == "gemm_blocks_per_sm":
        return _entered(_conv_override(blocks_per_sm=_int_arg(name, value)))
    if name == "gemm_tiles":
        return _entered(_conv_override(row_products=False))
    if name == "half_tiles":
        return _entered(_conv_override(half_products=True))
    if name == "vector_backward":
        if value not in ("", "scatter"):
            raise ValueError(f"variant vector_backward takes no value or =scatter, got {value!r}")
        scatter = {"gather_feature_grad": False} if value else {}
        return _entered(_sample_override(vector_backward=True, **scatter))
    raise ValueError(f"unknown variant {variant!r}: default, gather_chunk=N, gather_max_tiles=N, geometry_loop, "
                     "point_slices=N, rows_unordered, splat_two_pass, splat_chunk=N, "
                     "backward_max_registers=N, finish_per_voxel, strided_forward, strided_feature_grad, "
                     "gemm_blocks_per_sm=N, gemm_tiles, half_tiles, vector_backward[=scatter]")


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__)
        return None
    import stgs_kernels

    import peers

    undo = apply(argv[0])
    print(f"variant {argv[0]} of stgs_kernels at {stgs_kernels.__file__}", flush=True)
    try:
        return peers.main(argv[1:])
    finally:
        undo()


if __name__ == "__main__":
    main()
