from svflash_example import SmoothNormals

from svflash.testing import check_stage


def test_smooth_normals_conforms():
    report = check_stage(SmoothNormals)
    assert set(report.values()) == {"passed"}
