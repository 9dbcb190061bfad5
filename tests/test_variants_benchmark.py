"""benchmarks/variants.py: each variant sets the switch it names and puts it back."""

import pytest
import torch

from helpers import load_benchmark

variants = load_benchmark("variants")


class _Cuda:
    device = torch.device("cuda")  # a device object needs no GPU


def _plan(family: str, device_type: str):
    """The default plan of one family's call on ``device_type``: the splat's of 100 Gaussians of 18 channels."""
    from stgs_kernels import GridSpec
    from stgs_kernels.sampling import plan_sample
    from stgs_kernels.sparse_conv import plan_conv
    from stgs_kernels.splat import plan_splat

    if family == "splat":
        return plan_splat(1, 100, 18, GridSpec(origin=(0.0, 0.0, 0.0), voxel_size=1.0, shape=(8, 8, 8)), False,
                          device_type)
    return plan_sample(device_type) if family == "sample" else plan_conv(device_type)


@pytest.mark.parametrize("family,variant,field,value", [
    ("sample", "gather_chunk=3", "gather_chunk", 3), ("sample", "geometry_loop", "lane_channels", False),
    ("sample", "point_slices=4", "point_slices", 4), ("sample", "rows_unordered", "order_min_rows", 1 << 62),
    ("sample", "strided_forward", "vector_forward", False),
    ("sample", "strided_feature_grad", "vector_feature_grad", False),
    ("splat", "gather_max_tiles=500", "max_tiles", 500), ("splat", "splat_two_pass", "wide_backward", False),
    ("splat", "splat_chunk=48", "chunk_size", 48), ("splat", "finish_per_voxel", "row_channels", 0),
    ("conv", "gemm_blocks_per_sm=2", "blocks_per_sm", 2), ("conv", "gemm_tiles", "row_products", False),
    ("conv", "half_tiles", "half_products", True), ("sample", "vector_backward", "vector_backward", True)])
def test_a_variant_sets_its_plan_field_and_restores_it(family, variant, field, value):
    """Each variant changes its one field of the plans made while it holds, on both devices, and nothing else."""
    import dataclasses

    before = {d: _plan(family, d) for d in ("cuda", "cpu")}
    assert getattr(before["cuda"], field) != value
    undo = variants.apply(variant)
    assert {d: _plan(family, d) for d in before} == {d: dataclasses.replace(p, **{field: value})
                                                     for d, p in before.items()}
    undo()
    assert {d: _plan(family, d) for d in before} == before


def test_backward_max_registers_swaps_the_row_kernels_and_restores_them():
    """The capped kernels are new kernels with the option set, for every row width, and give the same gradients
    (on the CPU, where the option does not apply) as the ones they replace."""
    from stgs_kernels import GridSpec, splat_gaussians
    from stgs_kernels.splat import backward_kernels as R

    from helpers import random_gaussians, weighted_sum

    SMALL = GridSpec(origin=(-4.0, -3.0, -2.0), voxel_size=0.5, shape=(16, 12, 8))
    before = dict(R.ROW_KERNELS)
    ins = random_gaussians(1, 30, 18, SMALL, "cpu", seed=4)
    want = torch.autograd.grad(weighted_sum(splat_gaussians(*ins, SMALL)), ins)
    undo = variants.apply("backward_max_registers=72")
    try:
        assert set(R.ROW_KERNELS) == set(before)
        for width, kernel in R.ROW_KERNELS.items():
            assert kernel is not before[width] and kernel.options.get("cuda_max_registers") == 72
        got = torch.autograd.grad(weighted_sum(splat_gaussians(*ins, SMALL)), ins)
        for g, w in zip(got, want):
            torch.testing.assert_close(g, w, rtol=1e-5, atol=1e-6)
    finally:
        undo()
    assert R.ROW_KERNELS == before


def test_vector_backward_scatter_also_scatters_the_feature_gradient():
    """``vector_backward=scatter``: the vector backward with the feature gradient by its atomics, not gathered."""
    import dataclasses

    before = {d: _plan("sample", d) for d in ("cuda", "cpu")}
    undo = variants.apply("vector_backward=scatter")
    assert {d: _plan("sample", d) for d in before} == {
        d: dataclasses.replace(p, vector_backward=True, gather_feature_grad=False) for d, p in before.items()}
    undo()
    assert {d: _plan("sample", d) for d in before} == before


@pytest.mark.parametrize("bad", ["gather_chunk", "gather_chunk=0", "gather_chunk=x", "point_slices=-1", "chunk=4",
                                 "backward_max_registers=0", "splat_chunk=x", "vector_backward=gather"])
def test_bad_variants_are_refused(bad):
    with pytest.raises(ValueError, match="variant"):
        variants.apply(bad)


def test_a_run_passes_its_arguments_to_peers_and_restores_the_switch(tmp_path):
    from stgs_kernels.sampling import plan_sample

    before = plan_sample("cpu")
    res = variants.main(["gather_chunk=5", "--device", "cpu", "--small", "--repeats", "1", "--rows", "daf",
                         "--json", str(tmp_path / "v.json")])
    assert set(res["rows"]) == {"daf"} and (tmp_path / "v.json").exists()
    assert plan_sample("cpu") is before
