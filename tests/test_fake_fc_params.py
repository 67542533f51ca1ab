"""The fake FC's parameter seam (drivers/fake/fc_params.py) on its own."""

from __future__ import annotations

from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from rqd.drivers.fake.fc_params import PARAMS, STREAM_GROUPS, VEHICLE_PARM, vehicle_parm

TYPES = {mav.MAV_PARAM_TYPE_INT8: (-128, 127), mav.MAV_PARAM_TYPE_INT16: (-32768, 32767),
         mav.MAV_PARAM_TYPE_INT32: (-2**31, 2**31 - 1), mav.MAV_PARAM_TYPE_REAL32: None}


def test_names_fit_mavlink_and_defaults_fit_their_types() -> None:
    for name, spec in PARAMS.items():
        assert len(name) <= 16 and name == name.upper(), name  # PARAM_VALUE.param_id
        assert spec.ptype in TYPES, name
        rng = TYPES[spec.ptype]
        if spec.default is not None and rng is not None:
            assert float(spec.default).is_integer() and rng[0] <= spec.default <= rng[1], name
        assert spec.doc, name


def test_4_7_names_and_defaults_where_rqd_depends_on_them() -> None:
    assert "MAV_GCS_SYSID" in PARAMS and "MAV_SYSID" in PARAMS
    assert not {"SYSID_MYGCS", "SYSID_THISMAV", "ATC_ACCEL_FF"} & PARAMS.keys()
    assert PARAMS["DISARM_DELAY"].default == 10  # ArduCopter's (rqd.parm sets 0)
    assert PARAMS["FS_CRASH_CHECK"].default == 1
    assert set(STREAM_GROUPS) <= PARAMS.keys()
    assert all(PARAMS[g].default == 0 for g in STREAM_GROUPS)  # 4.7 streams nothing


def test_vehicle_parm_reads_names_and_values() -> None:
    parm = vehicle_parm()
    assert VEHICLE_PARM.name == "rqd.parm"
    assert parm["FRAME_CLASS"] == 16 and parm["DISARM_DELAY"] == 0


def test_vehicle_parm_names_the_bad_line(tmp_path: Path) -> None:
    f = tmp_path / "x.parm"
    f.write_text("# comment\nFRAME_CLASS 16\nDISARM_DELAY\n")
    with pytest.raises(ValueError, match=r"x.parm:3: expected NAME VALUE, got 'DISARM_DELAY'"):
        vehicle_parm(f)
    f.write_text("A,1\nB 2.5\n")
    assert vehicle_parm(f) == {"A": 1.0, "B": 2.5}
