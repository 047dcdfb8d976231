from svflash.testing import check_stage
from svflash_nehab import NehabGeometry


def test_nehab_geometry_conforms():
    report = check_stage(NehabGeometry)
    assert set(report.values()) == {"passed"}
