"""benchmarks/variants.py: each variant sets the switch it names and puts it back."""

import pytest
import torch

from stgs_kernels.sampling import custom_ops as SO
from stgs_kernels.sampling import feature_grad_kernels as FK

from helpers import load_benchmark

variants = load_benchmark("variants")


class _Cuda:
    device = torch.device("cuda")  # a device object needs no GPU


def test_gather_chunk_is_set_and_restored():
    before = FK.GATHER_CHUNK
    undo = variants.apply("gather_chunk=3")
    assert FK.GATHER_CHUNK == 3
    undo()
    assert FK.GATHER_CHUNK == before


def _splat_plan(device_type="cuda", channels=18):
    from stgs_kernels import GridSpec
    from stgs_kernels.splat import plan_splat

    return plan_splat(1, 100, channels, GridSpec(origin=(0.0, 0.0, 0.0), voxel_size=1.0, shape=(8, 8, 8)), False,
                      device_type)


@pytest.mark.parametrize("variant,field,value", [("gather_max_tiles=500", "max_tiles", 500),
                                                 ("splat_two_pass", "wide_backward", False),
                                                 ("splat_chunk=64", "chunk_size", 64),
                                                 ("finish_per_voxel", "row_channels", 0)])
def test_splat_variants_set_their_plan_field_and_restore_it(variant, field, value):
    before = {d: _splat_plan(d) for d in ("cuda", "cpu")}
    assert getattr(before["cuda"], field) != value
    undo = variants.apply(variant)
    for d in ("cuda", "cpu"):
        got = _splat_plan(d)
        assert getattr(got, field) == value
        assert got == __import__("dataclasses").replace(before[d], **{field: value})  # nothing else moves
    undo()
    assert {d: _splat_plan(d) for d in ("cuda", "cpu")} == before


def test_geometry_loop_turns_the_lane_kernel_off():
    assert SO._lane_channels(_Cuda, 8)
    undo = variants.apply("geometry_loop")
    assert not SO._lane_channels(_Cuda, 8)
    assert SO._backward_kernel(_Cuda, False, 8) is SO.BK.sample_geometry_backward_kernel
    undo()
    assert SO._backward_kernel(_Cuda, False, 8) is SO.BK.sample_geometry_lane_backward_kernel


def test_point_slices_caps_the_threads_per_row():
    assert SO._point_slices(_Cuda, 13, 100, 32) == 13
    undo = variants.apply("point_slices=4")
    assert SO._point_slices(_Cuda, 13, 100, 32) == 4
    assert SO._point_slices(_Cuda, 2, 100, 32) == 2
    assert SO._point_slices(torch.empty(0), 13, 100, 32) == 1  # the CPU's single slice stays
    undo()
    assert SO._point_slices(_Cuda, 13, 100, 32) == 13


def test_rows_unordered_puts_the_query_order_out_of_reach():
    from stgs_kernels.sampling import op as SP

    before = SP.ORDER_MIN_ROWS
    points = torch.zeros(1, 2 * before, 1, 3)
    assert SP.query_order(points).numel() == 2 * before  # enough rows: ordered
    undo = variants.apply("rows_unordered")
    assert SP.query_order(points).numel() == 0  # no order: the rows as they come
    undo()
    assert SP.ORDER_MIN_ROWS == before and SP.query_order(points).numel() == 2 * before


class _CudaFeatures(_Cuda):
    """Features on a GPU, as ``_channel_layout`` sees them: their dtype and a contiguous last dimension."""
    dtype = torch.float32

    @staticmethod
    def stride(dim):
        return 1


class _CudaHalfFeatures(_CudaFeatures):
    dtype = torch.float16


def test_strided_forward_turns_the_vector_layout_off():
    K = SO.K
    assert SO._channel_layout(_CudaFeatures, 128, 16) == (K.sample_forward_vector_kernel, 4, 32)
    # C or the groups not multiples of 4, or half-precision storage (8-byte vectors): strided
    for feats, C, group in ((_CudaFeatures, 130, 65), (_CudaFeatures, 128, 2), (_CudaHalfFeatures, 128, 16)):
        assert SO._channel_layout(feats, C, group)[0] is K.sample_forward_kernel
    assert SO._channel_layout(torch.empty(0), 128, 16)[0] is K.sample_forward_block_kernel
    undo = variants.apply("strided_forward")
    assert SO._channel_layout(_CudaFeatures, 128, 16) == (K.sample_forward_kernel, 4, 32)
    undo()
    assert SO._channel_layout(_CudaFeatures, 128, 16)[0] is K.sample_forward_vector_kernel


def test_strided_feature_grad_turns_the_vector_gradient_off():
    assert SO._vector_feature_grad(_CudaFeatures, 128, 16)
    assert not SO._vector_feature_grad(_CudaFeatures, 128, 2) and not SO._vector_feature_grad(torch.empty(0), 128, 16)
    undo = variants.apply("strided_feature_grad")
    assert not SO._vector_feature_grad(_CudaFeatures, 128, 16)
    undo()
    assert SO._vector_feature_grad(_CudaFeatures, 128, 16)


@pytest.mark.parametrize("variant,field,value", [("gemm_blocks_per_sm=2", "blocks_per_sm", 2),
                                                 ("gemm_tiles", "row_products", False)])
def test_conv_variants_set_their_plan_field_and_restore_it(variant, field, value):
    import dataclasses

    from stgs_kernels.sparse_conv import plan_conv

    before = plan_conv("cuda")
    assert getattr(before, field) != value
    undo = variants.apply(variant)
    assert plan_conv("cuda") == dataclasses.replace(before, **{field: value})
    undo()
    assert plan_conv("cuda") == before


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


@pytest.mark.parametrize("bad", ["gather_chunk", "gather_chunk=0", "gather_chunk=x", "point_slices=-1", "chunk=4",
                                 "backward_max_registers=0", "splat_chunk=x"])
def test_bad_variants_are_refused(bad):
    with pytest.raises(ValueError, match="variant"):
        variants.apply(bad)


def test_a_run_passes_its_arguments_to_peers_and_restores_the_switch(tmp_path):
    before = FK.GATHER_CHUNK
    res = variants.main(["gather_chunk=5", "--device", "cpu", "--small", "--repeats", "1", "--rows", "daf",
                         "--json", str(tmp_path / "v.json")])
    assert set(res["rows"]) == {"daf"} and (tmp_path / "v.json").exists()
    assert FK.GATHER_CHUNK == before
