"""benchmarks/accuracy.py: its differences are the ops' own (none against themselves, about one rounding in half)."""

import pytest
import torch

from helpers import load_benchmark

accuracy = load_benchmark("accuracy")


@pytest.mark.parametrize("dtype, u", [(torch.bfloat16, 2.0 ** -8), (torch.float16, 2.0 ** -11)])
def test_half_payloads_land_within_about_one_rounding_of_float64(dtype, u):
    row = accuracy.measure_op(accuracy._conv, dtype, torch.device("cpu"))
    assert row["output_dtype"] == str(dtype).replace("torch.", "")
    assert 0 < row["output"] <= 1.5 * u and 0 < row["gradients"] <= 2 * u


def test_a_float64_payload_measures_the_float64_op_against_itself():
    # the same computation both ways: the output is identical; the float32 geometry's gradients differ only by
    # their rounding to float32
    row = accuracy.measure_op(accuracy._aggregation, torch.float64, torch.device("cpu"))
    assert row["output"] == 0.0 and row["gradients"] <= 2.0 ** -23
