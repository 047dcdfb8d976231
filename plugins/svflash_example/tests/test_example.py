from svflash.testing import check_stage
from svflash_example import SmoothNormals


def test_smooth_normals_conforms():
    report = check_stage(SmoothNormals)
    assert set(report.values()) == {"passed"}
