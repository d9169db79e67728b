"""Both whole GoogLeNet PoseNet nets of real Caffe's nets.h5 (widths divided by 8, batch 2, 224×224).

In float64 every stored blob, input gradient and parameter gradient agrees with Caffe's float32 run
to ~1e-6.  Our float32 run agrees as closely in the forward pass; in the quaternion net (β = 500, loss
≈ 1.9e4) one max-pooling window of inception_4a/pool holds two values that round to the same float32
here but not in Caffe, so the gradient routes to the other one and early-layer gradients differ by up
to ~1e-3 relative.  That is rounding, not semantics: the float64 run resolves it as Caffe did.
"""
import h5py
import numpy as np
import pytest
import torch

from golden_utils import compare_case

TOL = 1e-4
CASES = ["posenet_euler_googlenet_div8", "posenet_quaternion_googlenet_div8_beta500"]


@pytest.mark.slow
@pytest.mark.parametrize("case", CASES)
def test_googlenet_float64_matches_caffe_everywhere(golden_dir, case):
    with h5py.File(golden_dir / "nets.h5", "r") as f:
        errs, bad = compare_case(f[case], tol=TOL, dtype=torch.float64)
    assert len(errs) > 100, f"{case}: only {len(errs)} quantities compared"
    assert not bad, f"{case}: relative errors above {TOL}: {bad}"
    assert max(errs.values()) < 1e-5


@pytest.mark.slow
@pytest.mark.parametrize("case", CASES)
def test_googlenet_float32_forward_matches_caffe(golden_dir, case):
    with h5py.File(golden_dir / "nets.h5", "r") as f:
        errs, bad = compare_case(f[case], tol=TOL, what=("output",))
    assert len(errs) > 40, "the quaternion case stores only outputs under 4096 values"
    assert not bad, f"{case}: relative errors above {TOL}: {bad}"


@pytest.mark.slow
def test_googlenet_float32_gradients_match_caffe(golden_dir):
    with h5py.File(golden_dir / "nets.h5", "r") as f:
        errs, bad = compare_case(f[CASES[0]], tol=TOL)
        assert not bad, f"{CASES[0]}: relative errors above {TOL}: {bad}"
        errs, _ = compare_case(f[CASES[1]], tol=TOL)
    diffs = np.array([e for k, e in errs.items() if "diff" in k])
    assert np.median(diffs) < 1e-5 and diffs.max() < 3e-3, "beyond the one near-tie (see docstring)"
