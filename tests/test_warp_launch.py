"""The launch helper: a recorded launch (CPU and CUDA) replayed with new arguments and sizes gives what a fresh
``wp.launch`` gives, and a replay with arguments of the wrong rank or count is refused."""

import ctypes

import pytest
import torch
import warp as wp

from stgs_kernels import _warp
from stgs_kernels.splat import covariance_kernels as K
from stgs_kernels.splat import support_kernels as S


@pytest.fixture(autouse=True)
def recorded_everywhere(monkeypatch):
    """These tests are of the recorded launches: used on CUDA here too, whatever the library's default there."""
    monkeypatch.setattr(_warp, "_cuda_launch", _warp._recorded_launch)
    monkeypatch.setattr(_warp, "_cpu_launch", _warp._recorded_launch)


@wp.kernel
def _inverse_covariance_kernel(scales: wp.array2d(dtype=float), rotations: wp.array2d(dtype=float), min_scale: float,
                               inv_cov: wp.array2d(dtype=float)):
    """The entries of A = R diag(1/s^2) R^T (``covariance_kernels``' function): a real kernel of four arguments."""
    i = wp.tid()
    a0, a1, a2, a3, a4, a5, sx, sy, sz = K.inverse_covariance_entries(
        scales[i, 0], scales[i, 1], scales[i, 2], rotations[i, 0], rotations[i, 1], rotations[i, 2], rotations[i, 3],
        min_scale)
    K.store_entries(inv_cov, i, a0, a1, a2, a3, a4, a5)


def _inverse_covariance(n, seed, device="cpu"):
    gen = torch.Generator().manual_seed(seed)
    s = torch.rand(n, 3, generator=gen) + 0.1
    r = torch.randn(n, 4, generator=gen)
    out = torch.full((n, 6), float("nan"))
    return s.to(device), r.to(device), out.to(device)


def test_replayed_launches_match_fresh_ones(device):
    kernel = _inverse_covariance_kernel
    dev = _warp.device_of(torch.zeros(1, device=device))
    # the same and new sizes (one past a CUDA block of 256), new tensors each time
    for n, seed in [(7, 0), (7, 1), (33, 2), (1, 3), (300, 4), (33, 5)]:
        s, r, out = _inverse_covariance(n, seed, device)
        _warp.launch(kernel, n, [s, r, _warp.scalar(torch.float32, 1e-4), out], like=s)
        want = torch.full((n, 6), float("nan"), device=device)
        wp.launch(kernel, dim=n, inputs=[wp.from_torch(s), wp.from_torch(r), 1e-4, wp.from_torch(want)], device=dev,
                  stream=wp.stream_from_torch(s.device) if dev.is_cuda else None)
        assert torch.isfinite(out).all()
        assert torch.equal(out, want)


def test_replays_run_on_torchs_current_stream(device):
    """A replay queued on a side stream runs after the torch work queued before it on that stream."""
    if device.type != "cuda":
        pytest.skip("streams are CUDA's")
    kernel = _inverse_covariance_kernel
    side = torch.cuda.Stream()
    for seed in range(3):
        s, r, out = _inverse_covariance(1 << 16, seed, device)
        want = torch.full_like(out, float("nan"))
        _warp.launch(kernel, s.shape[0], [s, r, _warp.scalar(torch.float32, 1e-4), want], like=s)
        side.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(side):
            torch.cuda._sleep(10_000_000)  # a long wait on the side stream: a launch elsewhere would overtake it
            s2 = s * 1.0
            _warp.launch(kernel, s.shape[0], [s2, r, _warp.scalar(torch.float32, 1e-4), out], like=s2)
        torch.cuda.current_stream().wait_stream(side)
        assert torch.equal(out, want)


def test_a_replay_with_wrong_arguments_is_refused(device):
    kernel = _inverse_covariance_kernel
    s, r, out = _inverse_covariance(5, 0, device)
    _warp.launch(kernel, 5, [s, r, _warp.scalar(torch.float32, 1e-4), out], like=s)  # recorded
    with pytest.raises(TypeError, match="rank"):
        _warp.launch(kernel, 5, [s.reshape(-1), r, _warp.scalar(torch.float32, 1e-4), out], like=s)
    with pytest.raises(TypeError, match="arguments"):
        _warp.launch(kernel, 5, [s, r, out], like=s)


def test_a_replay_with_a_wrong_dtype_is_refused(device):
    kernel = _inverse_covariance_kernel
    s, r, out = _inverse_covariance(5, 0, device)
    with pytest.raises(TypeError, match="float32"):  # the first (recording) launch checks too
        _warp.launch(kernel, 5, [s.double(), r, _warp.scalar(torch.float32, 1e-4), out], like=s)
    _warp.launch(kernel, 5, [s, r, _warp.scalar(torch.float32, 1e-4), out], like=s)
    with pytest.raises(TypeError, match="float32"):
        _warp.launch(kernel, 5, [s, r.double(), _warp.scalar(torch.float32, 1e-4), out], like=s)


def test_replays_take_broadcast_strided_tensors_and_new_scalars(device):
    """Views with other strides, broadcast (zero-stride) inputs and a changed scalar all reach the kernel."""
    kernel = _inverse_covariance_kernel
    s, r, out = _inverse_covariance(6, 0, device)
    _warp.launch(kernel, 6, [s, r, _warp.scalar(torch.float32, 1e-4), out], like=s)
    cases = [
        (s[0:1].expand(6, 3), r, 1e-4),  # broadcast rows
        (s, torch.randn(6, 8, device=device)[:, ::2], 1e-4),  # a strided view
        (s * 0.0, r, 0.05),  # scales below a new min_scale: all clamped to it
        (s, r, 1e-4),
    ]
    for scales, rots, min_scale in cases:
        got = torch.full((6, 6), float("nan"), device=device)
        _warp.launch(kernel, 6, [scales, rots, _warp.scalar(torch.float32, min_scale), got], like=s)
        want = torch.full((6, 6), float("nan"), device=device)
        # a Python float for the scalar
        _warp.launch(kernel, 6, [scales.contiguous(), rots.contiguous(), min_scale, want], like=s)
        ref = torch.full((6, 6), float("nan"), device=device)
        dev = _warp.device_of(s)
        wp.launch(kernel, dim=6, inputs=[wp.from_torch(scales.contiguous()), wp.from_torch(rots.contiguous()),
                                         min_scale, wp.from_torch(ref)], device=dev,
                  stream=wp.stream_from_torch(s.device) if dev.is_cuda else None)
        assert torch.isfinite(got).all()
        assert torch.equal(got, ref) and torch.equal(want, ref)


def test_cuda_parameter_addresses_let_descriptors_be_written_in_place():
    """On CUDA a launch reads its parameters through a table of their addresses: a replay may write a recorded
    descriptor in place only where the table points at that very object (checked here on a CPU launch given the
    table a CUDA launch builds)."""
    from warp._src.context import _build_cuda_kernel_params

    kernel = _inverse_covariance_kernel
    s, r, out = _inverse_covariance(4, 0)
    inputs = [s, r, _warp.scalar(torch.float32, 1e-4), out]
    entry = _warp._Recorded(kernel, 4, inputs, None, _warp.device_of(s), False, 0, [])
    entry.cmd.params_addr = _build_cuda_kernel_params(entry.cmd.params)
    slots = entry._slots(1, inputs)
    assert all(slot is not None for slot in slots)  # every argument written in place
    assert slots[0][0] is entry.cmd.params[1] and slots[2][1] is None  # an array's descriptor; a scalar
    entry.cmd.params_addr[1] = ctypes.c_void_p(0)  # the table points elsewhere: packed through Warp instead
    assert entry._slots(1, inputs)[0] is None


def test_a_first_launch_with_broadcast_inputs(device, monkeypatch):
    """The launch that records takes broadcast (zero-stride) inputs too: their compact copies live until it is
    queued."""
    monkeypatch.setattr(_warp._recorded, "table", {}, raising=False)  # nothing recorded yet in this thread
    kernel = _inverse_covariance_kernel
    n = 1 << 15
    s = (torch.rand(1, 3) + 0.1).to(device).expand(n, 3)
    r = torch.randn(1, 4).to(device).expand(n, 4)
    out = torch.full((n, 6), float("nan"), device=device)
    _warp.launch(kernel, n, [s, r, _warp.scalar(torch.float32, 1e-4), out], like=out)
    want = torch.full((1, 6), float("nan"), device=device)
    _warp.launch(kernel, 1, [s[:1].contiguous(), r[:1].contiguous(), 1e-4, want], like=out)
    assert torch.isfinite(want).all() and torch.equal(out, want.expand(n, 6))


def test_a_replay_takes_a_new_grid_and_keeps_the_same_one(device):
    """Grid structs (``_warp.grid_arg``) are packed anew only when the replay gets another grid object."""
    kernel = _warp.concrete_kernel(S.support_kernel, torch.float32)
    means = torch.tensor([[2.3, 2.3, 2.3]], device=device)
    inv_cov = torch.tensor([[4.0, 0.0, 0.0, 4.0, 0.0, 4.0]], device=device)
    radius, valid = means.new_empty(0, 1), torch.ones(1, dtype=torch.bool, device=device)

    def boxes(origin):
        box = torch.full((1, 6), -9, dtype=torch.int32, device=device)
        chunks = torch.empty(1, dtype=torch.int64, device=device)
        grid = _warp.grid_arg(origin, 0.5, (8, 8, 8), torch.float32)
        _warp.launch(kernel, 1, [means, inv_cov, radius, valid, 0, _warp.scalar(torch.float32, 3.0), 1, grid, 4,
                                 box, chunks], like=means)
        return box[0, :3].tolist(), grid

    first, grid = boxes((0.0, 0.0, 0.0))
    assert boxes((0.0, 0.0, 0.0)) == (first, grid)  # the same grid object: the same box
    moved, other = boxes((-1.0, -1.0, -1.0))
    assert other is not grid and moved == [f + 2 for f in first]  # 1 m = 2 voxels further from the origin
    assert boxes((0.0, 0.0, 0.0))[0] == first
    assert _warp.grid_arg((0.0, 0.0, 0.0), 0.5, (8, 8, 8), torch.float32) is grid
    assert _warp.grid_arg((0.0, 0.0, 0.0), 0.5, (8, 8, 8), torch.float64) is not grid
    # the same grid however its numbers are given (lists as an op passes them, ints, one voxel edge per axis)
    for origin, voxel, shape in (([0.0, 0.0, 0.0], 0.5, [8, 8, 8]), ((0, 0, 0), 0.5, (8.0, 8.0, 8.0)),
                                 ([0.0, 0.0, 0.0], [0.5, 0.5, 0.5], (8, 8, 8))):
        assert _warp.grid_arg(origin, voxel, shape, torch.float32) is grid
    assert _warp.grid_arg([0.0, 0.0, 0.0], (0.5, 0.5, 0.25), [8, 8, 8], torch.float32) is not grid


def test_gradients_of_channels_last_outputs_are_compacted_on_cuda_only(device):
    """``dense_rows``: a gradient laid out ``[B, C, X, Y, Z]``-contiguous, seen as the kernels' ``[B, V, C]``, is
    copied to contiguous rows on CUDA (coalesced channel reads) and read in place on the CPU; broadcast
    gradients are compacted on both; the values never change."""
    g = torch.randn(2, 5, 3, 4, 6, device=device)  # [B, C, X, Y, Z], contiguous
    rows = g.permute(0, 2, 3, 4, 1).reshape(2, -1, 5)  # the kernels' [B, V, C] view: channel stride V
    assert rows.stride(-1) != 1
    out = _warp.dense_rows(rows)
    assert torch.equal(out, rows)
    if device.type == "cuda":
        assert out.is_contiguous()
    else:
        assert out.data_ptr() == rows.data_ptr()
    wide = torch.ones(1, 1, 5, device=device).expand(2, 72, 5)
    assert _warp.dense_rows(wide).is_contiguous() and torch.equal(_warp.dense_rows(wide), wide)


@wp.kernel
def _scale_vectors_kernel(x: wp.array2d(dtype=wp.vec4), s: float, out: wp.array2d(dtype=wp.vec4)):
    tid = wp.tid()
    i = tid / x.shape[1]
    j = tid - i * x.shape[1]
    out[i, j] = s * x[i, j]


def _run_vectors(x, out):
    _warp.launch(_scale_vectors_kernel, out.shape[0] * (out.shape[1] // 4), [x, 2.0, out], like=out)


@pytest.mark.parametrize("launch", ["recorded", "direct"])
def test_tensors_passed_to_arrays_of_vectors(device, monkeypatch, launch):
    """A tensor passed to an array of 4-vectors is read with its last dimension grouped in 4's (``_warp.lanes``):
    new sizes and a row-strided view replay correctly, and a last dimension that is not a contiguous multiple
    of 4 is refused with a TypeError naming the argument (never read as garbage)."""
    if launch == "direct":
        monkeypatch.setattr(_warp, "_cuda_launch", _warp._direct_launch)
        monkeypatch.setattr(_warp, "_cpu_launch", _warp._direct_launch)
    assert _warp.lanes(_scale_vectors_kernel.adj.args[0].type) == 4
    assert _warp.lanes(_inverse_covariance_kernel.adj.args[0].type) == 1
    gen = torch.Generator().manual_seed(3)
    wide = torch.randn(9, 12, generator=gen).to(device)
    # new sizes, a view whose rows are 12 floats apart, and the first size again
    for x in (torch.randn(3, 8, generator=gen).to(device), torch.randn(5, 16, generator=gen).to(device),
              wide[:, 4:12], torch.randn(3, 8, generator=gen).to(device)):
        out = torch.full_like(x, float("nan"), memory_format=torch.contiguous_format)
        _run_vectors(x, out)
        assert torch.isfinite(out).all() and torch.equal(out, 2 * x)
    for bad, why in ((torch.zeros(3, 6, device=device), "multiple of 4"),
                     (torch.zeros(8, 3, device=device).t(), "contiguous")):
        with pytest.raises(TypeError, match=f"argument x .*{why}"):
            _run_vectors(bad, torch.zeros(3, 8, device=device))


def test_torch_stream_finds_a_known_stream_by_its_raw_handle(monkeypatch):
    """The handle of torch's current stream is found from the raw stream alone once made; a new stream (or a torch
    without the raw query) goes through torch's stream object. Torch's queries and Warp's wrapping are faked, so
    this runs without a GPU; the real streams are checked on CUDA above."""
    current = {"raw": 111}
    built, made = [], []

    class Stream:
        def __init__(self, device):
            self.device_index, self.cuda_stream = device.index, current["raw"]
            built.append(self.cuda_stream)

    like = type("Like", (), {"device": torch.device("cuda", 0)})()
    monkeypatch.setattr(_warp, "_streams", {})
    monkeypatch.setattr(_warp, "_raw_stream", lambda index: current["raw"] + 1000 * index)
    monkeypatch.setattr(torch.cuda, "current_stream", lambda device=None: Stream(device))
    monkeypatch.setattr(_warp.wp, "stream_from_torch",
                        lambda s: made.append(s.cuda_stream) or ("handle", s.cuda_stream))
    first = _warp.torch_stream(like)
    assert first == ("handle", 111) and built == [111] and made == [111]
    assert _warp.torch_stream(like) is first and built == [111]  # known: no torch stream object built
    current["raw"] = 222
    assert _warp.torch_stream(like) == ("handle", 222) and built == [111, 222] and made == [111, 222]
    current["raw"] = 111
    assert _warp.torch_stream(like) is first and built == [111, 222] and made == [111, 222]
    monkeypatch.setattr(_warp, "_raw_stream", None)  # a torch without the raw query: the stream object each time
    assert _warp.torch_stream(like) is first and built == [111, 222, 111] and made == [111, 222]


@pytest.mark.slow
@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without a GPU")
def test_no_missing_driver_warning_without_a_gpu_unless_debugging():
    """On a machine without an NVIDIA driver the ops run on the CPU without Warp's missing-driver warning on
    stderr; ``STGS_DEBUG=1`` shows it, and anything else written to stderr meanwhile still comes through."""
    import os
    import subprocess
    import sys

    code = ("import sys, torch\nfrom stgs_kernels import GridSpec, splat_gaussians\n"
            "g = GridSpec.from_pc_range([-1, -1, -1, 1, 1, 1], 0.5)\n"
            "splat_gaussians(torch.zeros(1, 2, 3), torch.ones(1, 2, 3), torch.randn(1, 2, 4), torch.ones(1, 2), "
            "torch.ones(1, 2, 2), g)\nprint('still here', file=sys.stderr)\n")
    env = {k: v for k, v in os.environ.items() if k != "STGS_DEBUG"}
    quiet = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    loud = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                          env={**env, "STGS_DEBUG": "1"})
    assert quiet.returncode == loud.returncode == 0, (quiet.stderr, loud.stderr)
    assert "Could not find or load the NVIDIA CUDA driver" not in quiet.stderr and "still here" in quiet.stderr
    assert "Could not find or load the NVIDIA CUDA driver" in loud.stderr
