"""DataFlash .bin writing: pymavlink's DFReader reads what the writer and the fake FC write."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink import DFReader
from pymavlink.dialects.v20 import ardupilotmega as mav
from support.fakeplant_stub import make_plant
from support.fault_harness import without_extnav

from rqd.config import load_config
from rqd.drivers.fake.dataflash import ARDUPILOT_FORMATS, DataFlashError, DataFlashWriter
from rqd.drivers.fake.fc import FakeFC, Mode
from rqd.drivers.fake.fc_link import FastRunner, InProcessLink


def read_all(path: Path) -> dict[str, list[dict[str, Any]]]:
    log = DFReader.DFReader_binary(str(path), zero_time_base=True)
    out: dict[str, list[dict[str, Any]]] = {}
    while (m := log.recv_match()) is not None:
        out.setdefault(m.get_type(), []).append(m.to_dict())
    return out


def test_round_trip_every_format_character(tmp_path: Path) -> None:
    p = tmp_path / "fmt.bin"
    with DataFlashWriter(p, formats={}) as w:
        w.define("TST", "QbBhHiIfdnNZ", "TimeUS,b,B,h,H,i,I,f,d,n,N,Z")
        w.define("TS2", "QcCeELM", "TimeUS,c,C,e,E,L,M")
        w.write("TST", 123456, -5, 250, -30000, 60000, -2_000_000, 4_000_000, 1.5, math.pi,
                "abcd", "sixteen_chars_ok", "a longer text")
        w.write("TS2", 123456, -12.34, 655.35, -1234.5, 99.99, 47.3977419, 4)
    d = read_all(p)
    m = {**d["TST"][0], **d["TS2"][0]}
    assert m["TimeUS"] == 123456 and m["b"] == -5 and m["B"] == 250 and m["h"] == -30000
    assert m["H"] == 60000 and m["i"] == -2_000_000 and m["I"] == 4_000_000
    assert m["f"] == 1.5 and m["d"] == pytest.approx(math.pi)
    assert m["n"] == "abcd" and m["N"] == "sixteen_chars_ok" and m["Z"] == "a longer text"
    assert m["c"] == pytest.approx(-12.34) and m["C"] == pytest.approx(655.35)
    assert m["e"] == pytest.approx(-1234.5) and m["E"] == pytest.approx(99.99)
    assert m["L"] == pytest.approx(47.3977419, abs=1e-7) and m["M"] == 4


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 2**40), st.floats(-1e6, 1e6, width=32),
                          st.integers(0, 65535)), min_size=1, max_size=30))
def test_records_come_back_in_order(tmp_path_factory: pytest.TempPathFactory,
                                    rows: list[tuple[int, float, int]]) -> None:
    p = tmp_path_factory.mktemp("df") / "rows.bin"
    with DataFlashWriter(p, formats={"ROW": ("QfH", "TimeUS,Val,Cnt")}) as w:
        for r in rows:
            w.write("ROW", *r)
    got = read_all(p)["ROW"]
    assert [(g["TimeUS"], g["Val"], g["Cnt"]) for g in got] == rows


def test_writer_refuses_bad_records(tmp_path: Path) -> None:
    w = DataFlashWriter(tmp_path / "bad.bin")
    with pytest.raises(DataFlashError, match="NOPE: not defined"):
        w.write("NOPE", 1)
    with pytest.raises(DataFlashError, match="15 values expected"):
        w.write("RCOU", 1, 2)
    with pytest.raises(DataFlashError, match="RCOU"):
        w.write("RCOU", 1, *([70000] * 14))  # does not fit uint16
    with pytest.raises(DataFlashError, match="text expected"):
        w.write("MSG", 1, 2.0)
    with pytest.raises(DataFlashError, match="5 format characters, 2 columns"):
        w.define("X", "QffBB", "TimeUS,A")
    with pytest.raises(DataFlashError, match="defined twice"):
        w.define("RCOU", "Q", "TimeUS")
    w.close()
    with pytest.raises(DataFlashError, match="closed"):
        w.write("MSG", 1, "late")


def test_fake_fc_log_reads_with_dfreader(tmp_path: Path) -> None:
    cfg = without_extnav(load_config("configs/sim.toml"))  # flown without rqd's mocap path
    plant = make_plant(cfg)
    path = tmp_path / "flight.bin"
    fc = FakeFC(cfg, plant, log=DataFlashWriter(path))
    link = InProcessLink(fc)
    run = FastRunner(plant, fc, [link])

    def cmd(c: int, *p: float) -> None:
        ps = [*p, *([0.0] * (7 - len(p)))]
        link.send_to_fc(mav.MAVLink_command_long_message(1, 1, c, 0, *ps), plant.t)

    cmd(400, 1)
    cmd(176, 1, 4)
    cmd(22, 0, 0, 0, 0, 0, 0, 1.0)
    run.run_for(4.0)
    cmd(21)
    run.run_for(5.0, until=lambda: not fc.armed)
    duration = plant.t
    fc.close()
    d = read_all(path)
    for kind in ("FMT", "PARM", "MODE", "RCOU", "ESC", "ATT", "BAT", "CTUN", "MSG"):
        assert d.get(kind), kind
    params = {m["Name"]: m["Value"] for m in d["PARM"]}
    assert params["SERVO_BLH_3DMASK"] == 15 and params["FS_GCS_TIMEOUT"] == 5.0
    assert [m["ModeNum"] for m in d["MODE"]] == [Mode.STABILIZE, Mode.GUIDED, Mode.LAND]
    n_rcou = len(d["RCOU"])
    assert n_rcou == pytest.approx(duration * 50, rel=0.05)
    assert len(d["ESC"]) == 4 * n_rcou
    assert {m["Instance"] for m in d["ESC"]} == {0, 1, 2, 3}
    hover = [m for m in d["CTUN"] if abs(m["Alt"] - 1.0) < 0.05]
    assert hover
    # in the hover: 3D outputs on the forward side of 1500 us (ArduPilot sends above 1500 as
    # the low band: forward with forward_band "low", below 1500 with "high"), ESC RPM
    # mechanical near hover speed
    mid = d["RCOU"][len(d["RCOU"]) // 3]
    if cfg_dshot_band() == "low":
        assert all(1500 < mid[f"C{i}"] <= 2000 for i in range(1, 5))
    else:
        assert all(1000 <= mid[f"C{i}"] < 1500 for i in range(1, 5))
    w_hover = math.sqrt(cfg.vehicle.weight / 4 / cfg.vehicle.rotor.k_f)
    rpm = [m["RPM"] for m in d["ESC"] if m["TimeUS"] == mid["TimeUS"]]
    assert all(r * 2 * math.pi / 60 == pytest.approx(w_hover, rel=0.1) for r in rpm)
    assert all(m["RawRPM"] == pytest.approx(m["RPM"] * 7) for m in d["ESC"])
    assert any("Disarming" in m["Message"] for m in d["MSG"])
    bat = d["BAT"][-1]
    assert bat["Volt"] > 10 and bat["CurrTot"] > 0
    att = d["ATT"][len(d["ATT"]) // 3]
    assert abs(att["Roll"]) < 5 and abs(att["Pitch"]) < 5


def test_formats_table_is_what_the_writer_declares(tmp_path: Path) -> None:
    p = tmp_path / "empty.bin"
    DataFlashWriter(p).close()
    fmts = {m["Name"]: m for m in read_all(p)["FMT"]}
    for name, (fmt, cols) in ARDUPILOT_FORMATS.items():
        assert fmts[name]["Format"] == fmt and fmts[name]["Columns"] == cols


def cfg_dshot_band() -> str:
    """The forward band of the bundled vehicle config."""
    from rqd.config import load_config
    return load_config(Path(__file__).resolve().parent.parent / "configs" / "sim.toml"
                       ).vehicle.dshot.forward_band
