"""Both whole GoogLeNet PoseNet nets of real Caffe's nets.h5 (widths divided by 8, batch 2, 224×224)."""
import h5py
import pytest

from golden_utils import compare_case

TOL = 1e-4


@pytest.mark.slow
@pytest.mark.parametrize("case", ["posenet_euler_googlenet_div8",
                                  "posenet_quaternion_googlenet_div8_beta500"])
def test_googlenet_posenet_matches_caffe(golden_dir, case):
    with h5py.File(golden_dir / "nets.h5", "r") as f:
        errs, bad = compare_case(f[case], tol=TOL)
    assert len(errs) > 50, f"{case}: only {len(errs)} quantities compared"
    assert not bad, f"{case}: relative errors above {TOL}: {bad}"
