"""Gaussian submanifold convolution: both product paths against the dense conv3d reference."""

import dataclasses

import pytest
import torch

from stgs_kernels import SubmanifoldConv3d, gaussian_neighbours, submanifold_conv3d
from stgs_kernels.sparse_conv import reference as ref
from stgs_kernels.testing import capture_cuda_graph

from helpers import assert_close

PC = [-4.0, -4.0, -2.0, 4.0, 4.0, 2.0]
ALGOS = ["per_offset", "implicit", "gemm"]


@pytest.fixture(params=["device", "flipped"])
def sizing(request, monkeypatch):
    """The rulebook's pair lists and tables sized as the device sizes them (the CPU exactly, CUDA for the most
    pairs there could be), or ("flipped") the other way: both layouts on either device."""
    if request.param == "flipped":
        from stgs_kernels.sparse_conv import rulebook

        exact = rulebook._exact
        monkeypatch.setattr(rulebook, "_exact", lambda dev: not exact(dev))
    return request.param


def make(B, K, C_in, C_out, k, device, dtype=torch.float32, seed=None, spread=1.1, duplicates=0):
    """Means over the grid and ``spread - 1`` beyond it (dropped), some Gaussians sharing voxels."""
    gen = torch.Generator().manual_seed(seed) if seed is not None else None
    lo, hi = torch.tensor(PC[:3]), torch.tensor(PC[3:])
    mid, half = (lo + hi) / 2, (hi - lo) / 2 * spread
    m = (torch.rand(B, K, 3, generator=gen) * 2 - 1) * half + mid
    if duplicates:
        m[:, :duplicates] = m[:, duplicates:2 * duplicates] + 0.01  # same voxel, slightly moved
    f = torch.randn(B, K, C_in, generator=gen)
    w = torch.randn(k ** 3, C_in, C_out, generator=gen) / (k ** 1.5)
    bias = torch.randn(C_out, generator=gen)
    mv = dict(device=device, dtype=dtype)
    return m.to(**mv), f.to(**mv).requires_grad_(), w.to(**mv).requires_grad_(), bias.to(**mv).requires_grad_()


@pytest.mark.parametrize("products", [None, "rows", "tiles"])
@pytest.mark.parametrize("whole_rows", [None, False])
@pytest.mark.parametrize("algorithm", ALGOS)
@pytest.mark.parametrize("B,K,C_in,C_out,k", [(1, 1, 1, 1, 1), (2, 300, 5, 7, 3), (1, 400, 8, 4, 5), (3, 50, 3, 3, 3),
                                             (1, 300, 40, 70, 3), (1, 200, 64, 64, 3)])
def test_forward_and_gradients_match_dense_reference(device, algorithm, B, K, C_in, C_out, k, whole_rows, products,
                                                     sizing, conv_plan_variant):
    # whole_rows=False: the row gathers and scatters a thread per (row, channel), the GPU's, on the CPU too;
    # products: the gemm path's products by pair_rows_kernels wherever the rows are whole 4-vectors, or always by
    # the tile GEMMs (None: the device's choice)
    if products is not None:
        if algorithm != "gemm" or whole_rows is not None:
            pytest.skip("the gemm path's product kernels")
        conv_plan_variant(row_products=products == "rows")
    if whole_rows is not None:
        if device.type != "cpu":
            pytest.skip("the CPU runs the GPU's row kernels; the GPU runs them anyway")
        conv_plan_variant(whole_rows=whole_rows)
    m, f, w, bias = make(B, K, C_in, C_out, k, device, duplicates=min(K // 4, 30))
    nb = gaussian_neighbours(m, 0.5, PC, k)
    out = submanifold_conv3d(f, nb, w, bias, algorithm=algorithm)
    ins = [t.detach().double().cpu().requires_grad_() for t in (f, w, bias)]
    exp = ref.submanifold_conv3d(ins[0], m.double().cpu(), ins[1], 0.5, PC, ins[2])
    assert out.shape == (B, K, C_out) and out.dtype == torch.float32
    assert_close(out, exp, rtol=1e-4, atol=1e-4, what="forward")
    go = torch.randn(out.shape, dtype=torch.float64)
    grads = torch.autograd.grad(out, [f, w, bias], go.to(out))
    exp_grads = torch.autograd.grad(exp, ins, go)
    for name, a, e in zip(["features", "weight", "bias"], grads, exp_grads):
        assert_close(a, e, rtol=1e-4, atol=1e-4, what=name)


@pytest.mark.parametrize("row_products", [False, True])  # (the float32 products' choice: half ones take the tiles)
@pytest.mark.parametrize("half, u", [(torch.float16, 2.0 ** -11), (torch.bfloat16, 2.0 ** -8)])
@pytest.mark.parametrize("B,K,C_in,C_out,k", [(1, 1, 1, 1, 1), (2, 300, 5, 7, 3), (1, 300, 40, 70, 3),
                                             (1, 200, 64, 64, 5)])
def test_half_features_on_the_tile_gemms_round_once(device, half, u, B, K, C_in, C_out, k, row_products,
                                                    conv_plan_variant):
    """Half features read as stored by the tile GEMMs (``ConvPlan.half_products``, on either device): the
    output in their dtype and every gradient in its input's, within a rounding or two of the float64 reference on
    the same half values (the voxel sums and the weight rounded to the features' dtype once, the products summed
    in float32), where products summed in half would be off by many."""
    conv_plan_variant(algorithm=2, half_products=True, row_products=row_products)
    m, f, w, bias = make(B, K, C_in, C_out, k, device, duplicates=min(K // 4, 30), seed=K + C_in)
    fh = f.detach().to(half).requires_grad_()
    nb = gaussian_neighbours(m, 0.5, PC, k)
    out = submanifold_conv3d(fh, nb, w, bias)
    assert out.dtype == half and out.shape == (B, K, C_out)
    # the reference on the values the products read: the features as given, the weight rounded to their dtype
    ins = [fh.detach().double().cpu().requires_grad_(), w.detach().to(half).double().cpu().requires_grad_(),
           bias.detach().double().cpu().requires_grad_()]
    exp = ref.submanifold_conv3d(ins[0], m.double().cpu(), ins[1], 0.5, PC, ins[2])
    scale = float(exp.detach().abs().max()) + 1e-30
    # the voxel sums (of Gaussians sharing a voxel) and the output each rounded once
    assert_close(out, exp, rtol=2 * u, atol=2 * u * scale, what=f"{half} forward")
    go = torch.randn(out.shape, dtype=torch.float64).to(half).double()
    grads = torch.autograd.grad(out, [fh, w, bias], go.to(device, half))
    assert [g.dtype for g in grads] == [half, torch.float32, torch.float32]
    for name, a, e in zip(["features", "weight", "bias"], grads, torch.autograd.grad(exp, ins, go)):
        assert_close(a, e, rtol=3 * u, atol=3 * u * (float(e.detach().abs().max()) + 1e-30), what=f"{half} {name}")


def test_inputs_exercise_duplicates_empty_and_borders():
    m, *_ = make(2, 300, 1, 1, 3, "cpu", seed=0, duplicates=30)
    nb = gaussian_neighbours(m, 0.5, PC, 3)
    slot = nb.slot
    assert (slot < 0).any(), "no dropped Gaussian"
    kept = slot[slot >= 0]
    assert kept.unique().numel() < kept.numel(), "no shared voxel"
    centre = 13  # offset (1, 1, 1) of a 3-cube
    alone = (nb.nbr >= 0).sum(1) == 1
    assert (alone & (nb.nbr[:, centre] >= 0)).any(), "no Gaussian without neighbours"
    coords, inside, shape = ref.voxel_coords(m, 0.5, PC)
    on_border = ((coords == 0) | (coords == torch.tensor(shape) - 1)).any(-1) & inside
    assert on_border.any(), "no Gaussian on a grid border"


@pytest.mark.parametrize("C_in,C_out", [(2, 3), (4, 8)])  # (4, 8): whole 4-vector rows (the CUDA row products)
@pytest.mark.parametrize("algorithm", ALGOS)
def test_gradcheck_float64(device, algorithm, sizing, C_in, C_out):
    m, f, w, bias = make(1, 12, C_in, C_out, 3, device, dtype=torch.float64, seed=1, spread=0.3, duplicates=2)
    nb = gaussian_neighbours(m, 0.5, PC, 3)
    assert nb.num_pairs > 12  # some Gaussians see others
    assert torch.autograd.gradcheck(lambda a, b, c: submanifold_conv3d(a, nb, b, c, algorithm=algorithm),
                                    (f, w, bias), eps=1e-6, atol=1e-6)


def test_realistic_size_paths_agree(device, sizing):
    # 25,600 Gaussians over the nuScenes grid, 32 -> 32 channels, kernel 5: every product path agrees with the first
    K = 25_600
    gen = torch.Generator().manual_seed(2)
    pc = [-50.0, -50.0, -5.0, 50.0, 50.0, 3.0]
    m = (torch.rand(1, K, 3, generator=gen) * torch.tensor([100.0, 100.0, 8.0]) - torch.tensor([50.0, 50.0, 5.0]))
    f = torch.randn(1, K, 32, generator=gen).to(device).requires_grad_()
    w = (torch.randn(125, 32, 32, generator=gen) * 0.02).to(device).requires_grad_()
    nb = gaussian_neighbours(m.to(device), 0.5, pc, 5)
    go = torch.randn(1, K, 32, generator=gen).to(device)
    results = []
    for algorithm in ALGOS:
        out = submanifold_conv3d(f, nb, w, algorithm=algorithm)
        results.append((out, *torch.autograd.grad(out, [f, w], go)))
    for other in results[1:]:
        for a, b in zip(results[0], other):
            assert_close(b, a, rtol=1e-4, atol=1e-4)


def test_module_weight_layout_matches_spconv_convention(device):
    # weight [C_out, kx, ky, kz, C_in]: kernel axes follow the index axes; checked against conv3d
    m, f, _, _ = make(1, 200, 4, 6, 3, device, seed=3, duplicates=10)
    layer = SubmanifoldConv3d(4, 6, kernel_size=3, grid_size=0.5, pc_range=PC, bias=True).to(device)
    with torch.no_grad():
        layer.weight.normal_()
        layer.bias.normal_()
    assert tuple(layer.weight.shape) == (6, 3, 3, 3, 4)
    out = layer(f, m)
    w = layer.weight.detach().reshape(6, 27, 4).permute(1, 2, 0)
    exp = ref.submanifold_conv3d(f.detach(), m, w, 0.5, PC, layer.bias.detach())
    assert_close(out, exp, rtol=1e-4, atol=1e-4)
    nb = layer.neighbours(m)
    # the same sums (the CUDA default adds tiles with atomics: equal up to float summation order)
    assert_close(layer(f, m, neighbours=nb), out, rtol=1e-6, atol=1e-6)
    from stgs_kernels.sparse_conv import op

    seen = []
    real = op.submanifold_conv3d
    for algorithm in ALGOS:  # the module hands its algorithm to the op
        other = SubmanifoldConv3d(4, 6, kernel_size=3, grid_size=0.5, pc_range=PC, bias=True,
                                  algorithm=algorithm).to(device)
        other.load_state_dict(layer.state_dict())
        assert other.algorithm == algorithm and algorithm in repr(other)
        op.submanifold_conv3d = lambda *a, **kw: seen.append(kw["algorithm"]) or real(*a, **kw)
        try:
            assert_close(other(f, m, neighbours=nb), exp, rtol=1e-4, atol=1e-4, what=algorithm)
        finally:
            op.submanifold_conv3d = real
    assert seen == ALGOS
    with pytest.raises(ValueError, match="algorithm"):
        SubmanifoldConv3d(4, 6, algorithm="fast")
    out.sum().backward()
    assert layer.weight.grad is not None and torch.isfinite(layer.weight.grad).all()


def test_module_builds_its_rulebook_on_its_current_grid(device):
    # without neighbours= the layer builds a rulebook only its call sees, on its grid checked once: a grid changed
    # on the layer afterwards is checked again and used, bad means are refused, inference mode works
    m, f, _, _ = make(2, 150, 4, 6, 3, device, seed=6, duplicates=5)
    layer = SubmanifoldConv3d(4, 6, kernel_size=3, grid_size=0.5, pc_range=PC, bias=True).to(device)
    with torch.no_grad():
        layer.bias.normal_()
    w = layer.weight.detach().reshape(6, 27, 4).permute(1, 2, 0)
    for size, pc in ((0.5, PC), (0.7, [-3.0, -4.0, -2.0, 4.0, 4.0, 2.5]), ([0.5, 0.6, 0.4], PC)):
        layer.grid_size, layer.pc_range = size, pc
        exp = ref.submanifold_conv3d(f.detach(), m, w, size, pc, layer.bias.detach())
        out = layer(f, m)
        assert_close(out, exp, rtol=1e-4, atol=1e-4, what=f"grid {size}, {pc}")
        assert_close(out, layer(f, m, neighbours=gaussian_neighbours(m, size, pc, 3)), rtol=1e-6, atol=1e-6)
        with torch.inference_mode():
            assert_close(layer(f, m), exp, rtol=1e-4, atol=1e-4, what="inference mode")
    gf, gw = torch.autograd.grad(layer(f, m).sum(), [f, layer.weight])
    assert torch.count_nonzero(gf) > 0 and torch.count_nonzero(gw) > 0
    layer.pc_range = [0.0, 0.0, 0.0, -1.0, 1.0, 1.0]
    with pytest.raises(ValueError, match="pc_range"):
        layer(f, m)
    layer.pc_range, layer.kernel_size = PC, 4
    with pytest.raises(ValueError, match="kernel_size"):
        layer(f, m)
    layer.kernel_size = 3
    with pytest.raises(ValueError, match="means"):
        layer(f, m[..., :2])
    with pytest.raises(TypeError, match="means"):
        layer(f, m.long())


def test_batches_never_mix_and_dropped_output_zero(device):
    m, f, w, bias = make(2, 100, 3, 3, 3, device, seed=4)
    m[1] = m[0]  # same positions in both batch items
    m[0, 0] = float("nan")
    m[0, 1] = 100.0
    nb = gaussian_neighbours(m, 0.5, PC, 3)
    out = submanifold_conv3d(f, nb, w, bias)
    one = submanifold_conv3d(f[1:], gaussian_neighbours(m[1:], 0.5, PC, 3), w, bias)
    assert_close(out[1:], one, rtol=1e-6, atol=1e-6)
    assert torch.count_nonzero(out[0, :2]) == 0
    gf = torch.autograd.grad(out.sum(), f)[0]
    assert torch.count_nonzero(gf[0, :2]) == 0


def test_module_reads_its_weight_as_it_is_on_every_call(device):
    # every change of the parameter shows in the next call's output, however it was made (in place, through
    # .data, through numpy, replaced), with or without gradients, and with gradients the parameter gets its own
    m, f, _, _ = make(1, 150, 4, 6, 3, device, seed=5, duplicates=5)
    layer = SubmanifoldConv3d(4, 6, kernel_size=3, grid_size=0.5, pc_range=PC).to(device)
    nb = layer.neighbours(m)

    def expected():
        w = layer.weight.detach().reshape(6, 27, 4).permute(1, 2, 0)
        return ref.submanifold_conv3d(f.detach(), m, w.to(f.dtype), 0.5, PC)

    with torch.no_grad():
        first = layer(f, m, neighbours=nb)
    assert_close(first, expected(), rtol=1e-4, atol=1e-4)
    tol = 0 if device.type == "cpu" else 1e-5  # CUDA's float atomics add in another order each call
    with torch.inference_mode():
        assert_close(layer(f, m, neighbours=nb), first, rtol=tol, atol=tol, what="inference mode")
    with torch.no_grad():
        layer.weight.mul_(-2.0)  # in place
        assert_close(layer(f, m, neighbours=nb), expected(), rtol=1e-4, atol=1e-4, what="written in place")
        layer.weight.data = torch.randn_like(layer.weight)  # other memory
        assert_close(layer(f, m, neighbours=nb), expected(), rtol=1e-4, atol=1e-4, what="new memory")
    with torch.inference_mode():
        layer(f, m, neighbours=nb)
    layer.weight.data.zero_()  # through .data, after an inference call: the output is zero
    with torch.inference_mode():
        assert torch.count_nonzero(layer(f, m, neighbours=nb)) == 0
    if device.type == "cpu":
        layer.weight.data.numpy()[...] = 1.0  # through numpy
        with torch.no_grad():
            assert_close(layer(f, m, neighbours=nb), expected(), rtol=1e-4, atol=1e-4, what="numpy")
    layer.weight = torch.nn.Parameter(torch.randn_like(layer.weight))  # another parameter
    with torch.inference_mode():
        out = layer(f, m, neighbours=nb)
    assert_close(out, expected(), rtol=1e-4, atol=1e-4, what="replaced")
    # a frozen layer's copy (made under inference mode) serves a call whose features need gradients
    layer.weight.requires_grad_(False)
    fg = f.detach().clone().requires_grad_()
    out = layer(fg, m, neighbours=nb)
    assert_close(out, expected(), rtol=1e-4, atol=1e-4, what="frozen")
    assert torch.isfinite(torch.autograd.grad(out.sum(), fg)[0]).all()
    layer.weight.requires_grad_(True)
    out = layer(f, m, neighbours=nb)
    assert layer.offset_weight()._base is not None  # a view: the gradient reaches the parameter
    g = torch.autograd.grad(out.sum(), layer.weight)[0]
    assert g.shape == layer.weight.shape and torch.count_nonzero(g) > 0


def brute_force_rulebook(m, k):
    """``slot [N]`` and ``nbr [N, k^3]`` from a search of every neighbour voxel's key in all sorted keys: a voxel's
    slot is the lowest index of its Gaussians."""
    coords, inside, (X, Y, Z) = ref.voxel_coords(m, 0.5, PC)
    B, K, _ = m.shape
    b = torch.arange(B)[:, None].expand(B, K)
    keys = (((b * X + coords[..., 0]) * Y + coords[..., 1]) * Z + coords[..., 2]).reshape(-1)
    inside = inside.reshape(-1)
    keys = torch.where(inside, keys, torch.full_like(keys, 2 ** 62))  # dropped: sort last, match nothing
    sorted_keys, order = torch.sort(keys, stable=True)  # each key's run starts with its lowest Gaussian

    def first(key):
        pos = torch.searchsorted(sorted_keys, key).clamp(max=keys.numel() - 1)
        return torch.where(sorted_keys[pos] == key, order[pos], torch.full_like(pos, -1))

    r = (k - 1) // 2
    a = torch.arange(k)
    d = torch.stack(torch.meshgrid(a, a, a, indexing="ij"), -1).reshape(-1, 3) - r  # offset o = (ax k + ay) k + az
    c = coords.reshape(-1, 1, 3) + d
    ok = inside[:, None] & (c >= 0).all(-1) & (c < torch.tensor([X, Y, Z])).all(-1)
    nkeys = ((b.reshape(-1, 1) * X + c[..., 0]) * Y + c[..., 1]) * Z + c[..., 2]
    nbr = torch.where(ok, first(nkeys), torch.full_like(nkeys, -1))
    slot = torch.where(inside, first(keys), torch.full_like(keys, -1))
    return slot, nbr


@pytest.mark.parametrize("B,K,k,crowd", [(1, 1, 1, 0), (2, 300, 3, 0), (1, 400, 5, 0), (3, 200, 7, 0),
                                         (1, 600, 5, 400), (2, 300, 3, 250)])
@pytest.mark.parametrize("keys", ["cells", "int32", "int64"])
def test_neighbour_table_matches_a_search_of_all_keys(device, B, K, k, crowd, keys, monkeypatch):
    # ``crowd`` Gaussians of each batch entry packed into 8 voxels: long runs of one key to step over; the slots
    # looked up in the cell table (what grids of up to CELL_TABLE_MAX cells get) or searched in the sorted voxel
    # keys, 32-bit (what larger grids get) or 64-bit (grids of 2^31 cells or more)
    import warp as wp

    from stgs_kernels.sparse_conv import rulebook

    if keys != "cells":
        monkeypatch.setattr(rulebook, "CELL_TABLE_MAX", 0)
        monkeypatch.setattr(rulebook, "_key_type", lambda cells: getattr(wp, keys))
    m = make(B, K, 1, 1, k, "cpu", dtype=torch.float64, seed=K + crowd)[0]
    if crowd:
        m[:, :crowd] = torch.rand(B, crowd, 3, dtype=torch.float64) * 0.98 + 0.01
    slot, nbr = brute_force_rulebook(m, k)
    nb = gaussian_neighbours(m.to(device), 0.5, PC, k)
    assert (slot < 0).any() or K < 50, "no dropped Gaussian"
    assert nb.slot.cpu().long().tolist() == slot.tolist()
    assert torch.equal(nb.nbr.cpu().long(), nbr)
    # each slot row's representative is a Gaussian of that slot; rows that are no Gaussian's slot have -1
    rep = nb.representative.cpu().long()
    slots = set(slot[slot >= 0].tolist())
    assert [p for p in range(B * K) if rep[p] >= 0] == sorted(slots)
    assert all(slot[rep[p]] == p for p in slots)
    assert nb.rows.cpu().tolist() == list(range(B * K))


@pytest.mark.parametrize("scan", ["flat", "rows"])
@pytest.mark.parametrize("B,K,k,duplicates", [(1, 0, 3, 0), (1, 1, 1, 0), (2, 300, 3, 20), (1, 2000, 5, 100)])
def test_rulebook_tables_match_a_plain_torch_build(device, B, K, k, duplicates, sizing, scan, monkeypatch):
    # the pair list and its tables, built here the plain way (nonzero over the neighbour table, Python loops);
    # the pair ranks summed over the whole table (what fits int32) or along each offset's row (what does not)
    from stgs_kernels.sparse_conv import gemm_kernels as G
    from stgs_kernels.sparse_conv import rulebook
    from stgs_kernels.sparse_conv.rulebook import PAIRS_PER_CHUNK, _exact

    if scan == "rows":
        monkeypatch.setattr(rulebook, "FLAT_SCAN_MAX", 0)

    m = make(B, K, 1, 1, k, device, seed=K, duplicates=duplicates)[0]
    nb = gaussian_neighbours(m, 0.5, PC, k)
    k3 = k ** 3
    nbr = nb.nbr.cpu()
    pairs = torch.nonzero(nbr.t() >= 0)  # (offset, gaussian), offset-major, Gaussian order within one
    counts = torch.bincount(pairs[:, 0], minlength=k3).tolist()
    tiles = [-(-c // G.PAIR_TILE) for c in counts]
    bounds, pair_out, pair_in = [0], [], []
    for o in range(k3):
        rows = pairs[pairs[:, 0] == o, 1]
        pad = tiles[o] * G.PAIR_TILE - rows.numel()
        pair_out += rows.tolist() + [-1] * pad
        pair_in += nbr[rows, o].tolist() + [-1] * pad
        bounds.append(bounds[-1] + tiles[o] * G.PAIR_TILE)
    assert nb.offset_bounds == tuple(bounds) and nb.pair_count == pairs.shape[0]
    assert nb.counts.cpu().tolist() == counts
    P = bounds[-1]
    # sized exactly, or for every Gaussian at every offset (N rounded up to whole tiles an offset)
    per_offset = -(-B * K // G.PAIR_TILE) * G.PAIR_TILE
    capacity = P if _exact(m.device) else k3 * per_offset
    assert nb.pair_out.shape == (capacity,) and nb.pair_in.shape == (capacity,)
    assert nb.pair_out.cpu().tolist() == pair_out + [-1] * (capacity - P)
    assert nb.pair_in.cpu().tolist() == pair_in + [-1] * (capacity - P)
    assert nb.tile_offset.shape == (capacity // G.PAIR_TILE,)
    assert nb.tile_offset[:P // G.PAIR_TILE].cpu().tolist() == [o for o in range(k3) for _ in range(tiles[o])]
    assert nb.firsts.shape == (3, k3 + 1) and nb.firsts[0].cpu().tolist() == bounds
    for row, table, size in ((1, nb.chunks, PAIRS_PER_CHUNK), (2, nb.gemm_chunks, G.WEIGHT_GRAD_PAIRS)):
        runs = [(a, min(a + size, bounds[o + 1]), o) for o in range(k3) for a in range(bounds[o], bounds[o + 1], size)]
        firsts = [0]
        for o in range(k3):
            firsts.append(firsts[-1] + sum(r[2] == o for r in runs))
        assert nb.firsts[row].cpu().tolist() == firsts
        cap = len(runs) if _exact(m.device) else k3 * -(-per_offset // size)
        assert table.shape == (3, cap) and table.dtype == torch.int32 and table.device == nb.device
        assert [tuple(r) for r in table[:, :len(runs)].t().cpu().tolist()] == runs


def test_offset_bounds_follow_firsts_however_written(device):
    # read from firsts on every call: after it is written in place, through .data, or replaced
    m = make(1, 200, 1, 1, 3, device, seed=3)[0]
    nb = gaussian_neighbours(m, 0.5, PC, 3)
    bounds = nb.offset_bounds
    assert bounds == tuple(nb.firsts[0].tolist()) and len(bounds) == 28
    nb.firsts[0, -1] += 64
    assert nb.offset_bounds == bounds[:-1] + (bounds[-1] + 64,)
    nb.firsts.data[0, -1] += 64
    assert nb.offset_bounds == bounds[:-1] + (bounds[-1] + 128,)
    other = dataclasses.replace(nb, firsts=nb.firsts.clone().fill_(0))
    assert other.offset_bounds == (0,) * len(bounds)


def test_empty_and_no_neighbours(device):
    m, f, w, _ = make(1, 0, 3, 2, 3, device)
    nb = gaussian_neighbours(m, 0.5, PC, 3)
    assert tuple(submanifold_conv3d(f, nb, w).shape) == (1, 0, 2)
    far = torch.tensor([[[-3.9, -3.9, -1.9], [3.9, 3.9, 1.9]]], device=device)
    f2 = torch.randn(1, 2, 3, device=device)
    out = submanifold_conv3d(f2, gaussian_neighbours(far, 0.5, PC, 3), w)
    centre = w.detach()[13]
    assert_close(out[0], f2[0] @ centre, rtol=1e-5, atol=1e-5)


def test_poisoned_allocations_do_not_leak(device):
    m, f, w, bias = make(1, 150, 4, 4, 3, device, seed=5, duplicates=10)
    nb = gaussian_neighbours(m, 0.5, PC, 3)
    expected = ref.submanifold_conv3d(f.detach(), m, w.detach(), 0.5, PC, bias.detach())
    original = torch.Tensor.new_empty

    def poisoned(self, *size, **kw):
        return original(self, *size, **kw).fill_(float("nan"))

    torch.Tensor.new_empty = poisoned
    try:
        outs = [submanifold_conv3d(f, nb, w, bias, algorithm=a) for a in ALGOS]
    finally:
        torch.Tensor.new_empty = original
    for out in outs:
        assert_close(out, expected, rtol=1e-4, atol=1e-4)


def test_cpu_and_cuda_agree():
    if not torch.cuda.is_available():
        pytest.skip("needs CUDA")
    m, f, w, bias = make(2, 2000, 16, 16, 5, "cpu", seed=6, duplicates=100)
    nb = gaussian_neighbours(m, 0.5, PC, 5)
    out = submanifold_conv3d(f, nb, w, bias)
    go = torch.randn(out.shape, generator=torch.Generator().manual_seed(0))
    g = torch.autograd.grad(out, [f, w, bias], go)
    cu = [t.detach().cuda().requires_grad_() for t in (f, w, bias)]
    out_cu = submanifold_conv3d(cu[0], gaussian_neighbours(m.cuda(), 0.5, PC, 5), cu[1], cu[2])
    g_cu = torch.autograd.grad(out_cu, cu, go.cuda())
    assert_close(out_cu, out, rtol=1e-4, atol=1e-4)
    for a, e in zip(g_cu, g):
        assert_close(a, e, rtol=1e-4, atol=1e-3)


@pytest.mark.parametrize("algorithm", ALGOS)
def test_cuda_graph_replay_matches_eager(algorithm):
    # forward and backward launch no host sync: captured once as a CUDA graph, replays on refilled inputs
    # give the eager results of those inputs
    if not torch.cuda.is_available():
        pytest.skip("needs CUDA")
    m, f, w, bias = make(1, 3000, 24, 40, 5, "cuda", seed=7, duplicates=50)
    nb = gaussian_neighbours(m, 0.5, PC, 5)
    go = torch.randn(1, 3000, 40, device="cuda")

    def step():
        out = submanifold_conv3d(f, nb, w, bias, algorithm=algorithm)
        return (out, *torch.autograd.grad(out, [f, w, bias], go))

    assert_replays_match_eager(step, (f, w, bias), [make(1, 3000, 24, 40, 5, "cuda", seed=seed)[1:] for seed in (8, 9)])


def assert_replays_match_eager(step, inputs, refills):
    """``step()`` (returning the output and the gradients of features, weight and bias) captured as a CUDA graph:
    for each of ``refills`` copied into ``inputs`` in place, the replay (its outputs poisoned first) gives the
    eager ``step()``'s results."""
    replay, static = capture_cuda_graph(step)
    for refill in refills:
        with torch.no_grad():
            for t, new in zip(inputs, refill):
                t.copy_(new)
        for t in static:
            t.fill_(float("nan"))
        replay()
        expected = step()
        for name, a, e in zip(["out", "features", "weight", "bias"], static, expected):
            assert_close(a, e, rtol=1e-4, atol=1e-4, what=name)


def test_cuda_graph_captures_the_rulebook_build():
    # on CUDA the build reads nothing back (its tables are sized for the most pairs there could be): the build
    # and the convolution over it capture as one graph, and replays on other means of the same size give the
    # eager results of those means
    if not torch.cuda.is_available():
        pytest.skip("needs CUDA")
    m, f, w, bias = make(1, 3000, 24, 40, 5, "cuda", seed=7, duplicates=50)
    go = torch.randn(1, 3000, 40, device="cuda")

    def step():
        out = submanifold_conv3d(f, gaussian_neighbours(m, 0.5, PC, 5), w, bias)
        return (out, *torch.autograd.grad(out, [f, w, bias], go))

    assert_replays_match_eager(step, (m, f, w, bias), [make(1, 3000, 24, 40, 5, "cuda", seed=seed, duplicates=d)
                                                       for seed, d in ((8, 0), (9, 400))])


def test_cuda_graph_of_the_layer_builds_its_rulebook_and_reads_its_current_weight():
    # SubmanifoldConv3d without neighbours=: the call's rulebook build captures with the convolution, for training
    # steps and for inference calls; an inference replay reads the weight as it is at the replay, even after a
    # training call let the layer's kept copy of it go and the weight changed in place
    if not torch.cuda.is_available():
        pytest.skip("needs CUDA")
    m, f, _, _ = make(1, 3000, 24, 40, 5, "cuda", seed=7, duplicates=50)
    layer = SubmanifoldConv3d(24, 40, 5, grid_size=0.5, pc_range=PC, bias=True).cuda()
    go = torch.randn(1, 3000, 40, device="cuda")

    def step():
        out = layer(f, m)
        return (out, *torch.autograd.grad(out, [f, layer.weight, layer.bias], go))

    refills = [(mm, ff, torch.randn_like(layer.weight), torch.randn_like(layer.bias))
               for mm, ff in (make(1, 3000, 24, 40, 5, "cuda", seed=seed, duplicates=d)[:2]
                              for seed, d in ((8, 0), (9, 400)))]
    assert_replays_match_eager(step, (m, f, layer.weight, layer.bias), refills)

    def infer():
        with torch.no_grad():
            return layer(f, m)

    infer()  # the layer keeps a contiguous copy of its weight for such calls
    replay, static = capture_cuda_graph(infer)
    step()  # a training call: the kept copy is let go
    with torch.no_grad():
        layer.weight.mul_(-0.5)
        m.copy_(make(1, 3000, 24, 40, 5, "cuda", seed=10)[0])
    static.fill_(float("nan"))
    replay()
    assert_close(static, infer(), rtol=1e-4, atol=1e-4, what="inference replay")


def test_torch_compile_and_opcheck(device):
    m, f, w, bias = make(1, 60, 3, 3, 3, device, seed=7)
    nb = gaussian_neighbours(m, 0.5, PC, 3)
    fn = torch.compile(lambda a, b: submanifold_conv3d(a, nb, b), backend="aot_eager", fullgraph=True)
    assert_close(fn(f.detach(), w.detach()), submanifold_conv3d(f.detach(), nb, w.detach()), rtol=1e-6, atol=1e-6)
    # the custom op (rulebook as one Tensor[] argument): schema, fake tensor and autograd registration
    from stgs_kernels.sparse_conv import op, plan_conv, rulebook
    from stgs_kernels.sparse_conv.plan import ALGORITHMS

    for algorithm in ALGORITHMS:
        args = (f.detach().reshape(60, 3).requires_grad_(), w.detach().requires_grad_(), rulebook.rulebook_tensors(nb),
                list(nb.offset_bounds), plan_conv(device.type, algorithm).args())
        torch.library.opcheck(op.ops._subm_conv.op, args)
    # half features on the tile GEMMs: a float32 output from half features, the weight's gradient in its dtype
    half_plan = dataclasses.replace(plan_conv(device.type, "gemm"), half_products=True)
    args = (f.detach().reshape(60, 3).to(torch.bfloat16).requires_grad_(), w.detach().requires_grad_(),
            rulebook.rulebook_tensors(nb), [], half_plan.args())
    torch.library.opcheck(op.ops._subm_conv.op, args)


def test_bad_input(device):
    m, f, w, bias = make(1, 10, 3, 2, 3, device, seed=8)
    nb = gaussian_neighbours(m, 0.5, PC, 3)
    with pytest.raises(ValueError, match="means"):
        gaussian_neighbours(m[0], 0.5, PC, 3)
    with pytest.raises(TypeError, match="means"):
        gaussian_neighbours(m.long(), 0.5, PC, 3)
    with pytest.raises(ValueError, match="kernel_size"):
        gaussian_neighbours(m, 0.5, PC, 4)
    with pytest.raises(ValueError, match="grid_size"):
        gaussian_neighbours(m, 0.0, PC, 3)
    with pytest.raises(ValueError, match="pc_range"):
        gaussian_neighbours(m, 0.5, [0, 0, 0, -1, 1, 1], 3)
    # grids past the rulebook's integer coordinates or keys (they wrapped and dropped every Gaussian)
    with pytest.raises(ValueError, match="32-bit"):
        gaussian_neighbours(m, 1e-9, [-4e9, -4e9, -4e9, 4e9, 4e9, 4e9], 3)
    with pytest.raises(ValueError, match="64-bit"):
        gaussian_neighbours(m.expand(12, -1, -1), 1e-4, [-5e1, -5e1, -5e1, 5e1, 5e1, 5e1], 3)
    from stgs_kernels.sparse_conv import rulebook

    assert rulebook._key_type(2 ** 31 - 2).__name__ == "int32" and rulebook._key_type(2 ** 31 - 1).__name__ == "int64"
    with pytest.raises(ValueError, match="features"):
        submanifold_conv3d(f[:, :5], nb, w)
    with pytest.raises(ValueError, match="weight"):
        submanifold_conv3d(f, nb, w[:5])
    with pytest.raises(ValueError, match="bias"):
        submanifold_conv3d(f, nb, w, bias[:1])
    with pytest.raises(TypeError, match="neighbours"):
        submanifold_conv3d(f, None, w)
    with pytest.raises(ValueError, match="algorithm"):
        submanifold_conv3d(f, nb, w, algorithm="fast")
    with pytest.raises(ValueError, match="kernel_size"):
        SubmanifoldConv3d(3, 3, kernel_size=2)
    if torch.cuda.is_available():
        other = "cpu" if device.type == "cuda" else "cuda"
        with pytest.raises(ValueError, match="weight"):
            submanifold_conv3d(f, nb, w.to(other))


def test_changed_rulebook_is_checked_before_use(device, sizing):
    # a rulebook changed after gaussian_neighbours() (written in place, through .data or numpy, fields replaced)
    # never crashes the process: a table of another dtype, device or shape is refused on either device; on the
    # CPU changed values too; on CUDA (no read-back) the kernels read them bounds-checked, and the process and
    # later calls go on unharmed. A consistent rebuilt one works.
    m, f, w, _ = make(2, 120, 3, 2, 3, device, seed=9, duplicates=5)
    f, w = f.detach(), w.detach()
    expected = submanifold_conv3d(f, gaussian_neighbours(m, 0.5, PC, 3), w)
    cpu = device.type == "cpu"

    def changed(change):
        nb = gaussian_neighbours(m, 0.5, PC, 3)
        out = change(nb)
        return out if isinstance(out, type(nb)) else nb

    def refused(change, match):
        with pytest.raises(ValueError, match=match):
            submanifold_conv3d(f, changed(change), w)

    def values(change, match):
        if cpu:
            refused(change, match)
            return
        nb = changed(change)
        for algorithm in ALGOS:
            out = submanifold_conv3d(f, nb, w, algorithm=algorithm)
            torch.cuda.synchronize()
            assert out.shape == expected.shape

    values(lambda nb: nb.nbr.fill_(10 ** 6), "reach 1000000")
    values(lambda nb: nb.slot.__setitem__(0, -2), "reach -2")
    values(lambda nb: nb.pair_in.__setitem__(-1, 240), "reach 240")  # a view of the pair table, N = 240
    values(lambda nb: nb.chunks.__setitem__((1, 0), 10 ** 6), "chunks")
    values(lambda nb: setattr(nb.slot, "data", torch.full_like(nb.slot, 300)), "reach 300")
    values(lambda nb: nb.pair_in.data.fill_(10 ** 7), "reach 10000000")
    values(lambda nb: nb.tile_offset.data.fill_(10 ** 6), "tile_offset")
    values(lambda nb: nb.gemm_chunks.data.fill_(-(10 ** 6)), "gemm_chunks")
    if cpu:
        refused(lambda nb: nb.nbr.numpy().__setitem__((0, 0), 10 ** 6), "reach 1000000")  # no torch write at all
    values(lambda nb: nb.counts.__setitem__(-1, 10 ** 6), "pair counts")
    values(lambda nb: nb.counts.__setitem__(0, nb.counts[0] + 64), "firsts")  # more tiles than the tables
    values(lambda nb: nb.firsts.__setitem__((0, 1), 1), "firsts")
    values(lambda nb: nb.firsts.__setitem__((2, -1), 10 ** 6), "firsts")
    values(lambda nb: nb.firsts.__setitem__((0, -1), 10 ** 7), "firsts")
    values(lambda nb: dataclasses.replace(nb, gemm_chunks=nb.gemm_chunks[:, :1].contiguous()), "too small")
    values(lambda nb: dataclasses.replace(nb, tile_offset=nb.tile_offset.flip(0)), "tile_offset")
    refused(lambda nb: dataclasses.replace(nb, pair_out=torch.zeros(3, dtype=torch.int32, device=device)), "shape")
    refused(lambda nb: dataclasses.replace(nb, rows=nb.rows.long()), "int32")
    refused(lambda nb: dataclasses.replace(nb, counts=nb.counts[:-1].clone()), "shape")
    refused(lambda nb: dataclasses.replace(nb, num_gaussians=1000), "shape")
    refused(lambda nb: dataclasses.replace(nb, tile_offset=nb.tile_offset[:-1].clone()), "tiles")
    with torch.inference_mode():  # built in inference mode, then written there
        nb = gaussian_neighbours(m, 0.5, PC, 3)
        nb.representative.fill_(-7)
        if cpu:
            with pytest.raises(ValueError, match="reach -7"):
                submanifold_conv3d(f, nb, w)
    # in-range tables rebuilt by hand are checked and used, and calls after the changed ones are unharmed
    nb = dataclasses.replace(gaussian_neighbours(m, 0.5, PC, 3), nbr=gaussian_neighbours(m, 0.5, PC, 3).nbr.clone())
    for algorithm in ALGOS:
        assert_close(submanifold_conv3d(f, nb, w, algorithm=algorithm), expected, rtol=1e-5, atol=1e-5)


def test_a_non_finite_pc_range_is_refused():
    m = torch.zeros(1, 3, 3)
    for bad in ([-1, -1, -1, float("inf"), 1, 1], [float("nan"), -1, -1, 1, 1, 1]):
        with pytest.raises(ValueError, match="pc_range"):
            gaussian_neighbours(m, 0.5, bad, 3)
        with pytest.raises(ValueError, match="pc_range"):
            SubmanifoldConv3d(2, 2, 3, grid_size=0.5, pc_range=bad)
