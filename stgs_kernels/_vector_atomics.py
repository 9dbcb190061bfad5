"""Native snippets shared by kernel modules: 4 neighbouring float32 channels added with one vector atomic, and sums
over the lanes of a CUDA warp by shuffles.

``red.global.add.v4.f32`` (sm_90 and later) adds a 16-byte run in one atomic operation, a quarter of the operations
of scalar adds; older GPUs take four scalar atomics, the CPU plain adds. The address must be 16-byte aligned (a run
of 4 channels starting at a multiple of 4 in a contiguous float32 tensor).
"""

from __future__ import annotations

import warp as wp


def add4_snippet(address: str) -> str:
    """The native code of ``*address + e += v[e]`` for e < 4 (``address`` a C++ expression of a ``float*``)."""
    return f"""
float* p = {address};
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 900
asm volatile("red.global.add.v4.f32 [%0], {{%1, %2, %3, %4}};"
             :: "l"(p), "f"(v.c[0]), "f"(v.c[1]), "f"(v.c[2]), "f"(v.c[3]) : "memory");
#elif defined(__CUDA_ARCH__)
atomicAdd(p, v.c[0]); atomicAdd(p + 1, v.c[1]); atomicAdd(p + 2, v.c[2]); atomicAdd(p + 3, v.c[3]);
#else
p[0] += v.c[0]; p[1] += v.c[1]; p[2] += v.c[2]; p[3] += v.c[3];
#endif
"""


@wp.func_native(add4_snippet("wp::address(a, i, j, c)"))
def _add4_3d_float32(a: wp.array3d(dtype=wp.float32), i: int, j: int, c: int, v: wp.vec4f): ...


@wp.func
def add4_3d(a: wp.array3d(dtype=wp.float32), i: int, j: int, c: int, v: wp.vec4f):
    """``a[i, j, c + e] += v[e]`` for e < 4, atomically (one vector atomic where the GPU has it)."""
    _add4_3d_float32(a, i, j, c, v)


@wp.func
def add4_3d(a: wp.array3d(dtype=wp.float64), i: int, j: int, c: int, v: wp.vec4d):  # noqa: F811 (overload)
    """The float64 instance: four scalar atomics (no vector atomic of doubles)."""
    for e in range(4):
        wp.atomic_add(a, i, j, c + e, v[e])


_WARP_LANES = """
#if defined(__CUDA_ARCH__)
return 32;
#else
return 1;
#endif
"""


@wp.func_native(_WARP_LANES)
def warp_lanes() -> int:
    """Lanes that share a thread's warp-level sums: 32 on CUDA (a warp), 1 on the CPU (threads run one by one).
    A kernel laid out by it gives a warp's 32 consecutive threads (blocks of a multiple of 32) one work item on
    CUDA and one thread each item on the CPU."""
    ...


# the sum of x over each aligned segment of ``width`` lanes (a power of two, at most 32) of a CUDA warp, in every
# lane of it, by xor shuffles; the whole warp must reach it together. On the CPU (one lane) x itself.
_SEGMENT_SUM = """
auto s = x;
#if defined(__CUDA_ARCH__)
for (int o = 1; o < width; o <<= 1)
    s += __shfl_xor_sync(0xffffffffu, s, o);
#endif
return s;
"""


@wp.func_native(_SEGMENT_SUM)
def _segment_sum_float32(x: wp.float32, width: int) -> wp.float32: ...


@wp.func_native(_SEGMENT_SUM)
def _segment_sum_float64(x: wp.float64, width: int) -> wp.float64: ...


@wp.func
def segment_sum(x: wp.float32, width: int):
    """The sum of ``x`` over this lane's aligned segment of ``width`` lanes (a power of two dividing
    :func:`warp_lanes`), in every lane of it: a warp shuffle per halving, no shared memory, no barrier."""
    return _segment_sum_float32(x, width)


@wp.func
def segment_sum(x: wp.float64, width: int):  # noqa: F811 (overload)
    """The float64 instance."""
    return _segment_sum_float64(x, width)
