import pytest
import torch


def _devices():
    devs = ["cpu"]
    if torch.cuda.is_available():
        devs.append("cuda")
    return devs


DEVICES = _devices()


@pytest.fixture(params=DEVICES)
def device(request):
    return torch.device(request.param)


def pytest_report_header(config):
    return f"stgs test devices: {DEVICES}"


# References run in exact float32 on CUDA: cuDNN convolutions (and, on some builds, matmuls) default to TF32,
# whose 10-bit mantissa puts the reference itself ~1e-3 off, more than the float32 tolerances of the tests.
torch.backends.cudnn.allow_tf32 = False
torch.backends.cuda.matmul.allow_tf32 = False


def _variants(override):
    import contextlib

    with contextlib.ExitStack() as stack:
        yield lambda **fields: stack.enter_context(override(**fields))


@pytest.fixture
def plan_variant():
    """``plan_variant(**fields)``: every splat plan made for the rest of the test takes these ``SplatPlan`` fields
    (``stgs_kernels.splat.override_plan``), as a test of a variant chooses it."""
    from stgs_kernels.splat import override_plan

    yield from _variants(override_plan)


@pytest.fixture
def conv_plan_variant():
    """``conv_plan_variant(**fields)``: the same for the convolution's ``ConvPlan``
    (``stgs_kernels.sparse_conv.override_conv_plan``)."""
    from stgs_kernels.sparse_conv import override_conv_plan

    yield from _variants(override_conv_plan)


@pytest.fixture
def sample_plan_variant():
    """``sample_plan_variant(**fields)``: the same for the sampling's ``SamplePlan``
    (``stgs_kernels.sampling.override_sample_plan``)."""
    from stgs_kernels.sampling import override_sample_plan

    yield from _variants(override_sample_plan)
