from svflash_nehab import NehabGeometry

from svflash.testing import check_stage


def test_nehab_geometry_conforms():
    report = check_stage(NehabGeometry)
    assert set(report.values()) == {"passed"}
