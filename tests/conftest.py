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


@pytest.fixture
def plan_variant():
    """``plan_variant(**fields)``: every splat plan made for the rest of the test takes these ``SplatPlan`` fields
    (``stgs_kernels.splat.override_plan``), as a test of a variant chooses it."""
    import contextlib

    from stgs_kernels.splat import override_plan

    with contextlib.ExitStack() as stack:
        yield lambda **fields: stack.enter_context(override_plan(**fields))
