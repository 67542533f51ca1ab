"""Config loading and validation, and `rqd config check`."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from rqd.cli import main
from rqd.config import ConfigError, bundled_config_dir, load_config, parse_config

CONFIGS = Path(__file__).resolve().parent.parent / "configs"


@pytest.mark.parametrize("name", ["sim.toml", "jetson.toml"])
def test_bundled_configs_load(name: str) -> None:
    cfg = load_config(CONFIGS / name)
    assert cfg.vehicle.mass == 1.5
    assert cfg.zenoh.multicast_scouting is False


def test_jetson_uses_real_hardware() -> None:
    cfg = load_config(CONFIGS / "jetson.toml")
    assert cfg.links.fc.url.startswith("serial:///dev/ttyTHS")
    assert cfg.links.servo.interface == "socketcan" and cfg.links.servo.channel == "can0"


def test_sim_is_loopback() -> None:
    cfg = load_config(CONFIGS / "sim.toml")
    assert "127.0.0.1" in cfg.links.fc.url
    assert all("127.0.0.1" in e for e in (*cfg.zenoh.listen, *cfg.zenoh.connect))


def test_bundled_dir_is_the_configs_folder() -> None:
    assert (bundled_config_dir() / "roller-quadrotor.toml").is_file()


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "c.toml"
    p.write_text(text)
    return p


def _paths(err: ConfigError) -> list[str]:
    return [p.path for p in err.problems]


BASE = 'include = ["roller-quadrotor.toml"]\n'
ENABLED = "true"  # the value rqd must refuse for scouting (it never uses multicast)


@pytest.mark.parametrize(("snippet", "path"), [
    ("[vehicle]\nmass = -1\n", "vehicle.mass"),
    ("[vehicle]\nmass = 'heavy'\n", "vehicle.mass"),
    ("[vehicle.wheel]\ngear_ratio = 0\n", "vehicle.wheel.gear_ratio"),
    ("[vehicle.wheel]\ngear_efficiency = 1.2\n", "vehicle.wheel.gear_efficiency"),
    ("[vehicle.rotor]\nk_f = -1e-7\n", "vehicle.rotor.k_f"),
    ("[vehicle.rotor]\nspin = [1, 1, 1, -1]\n", "vehicle.rotor"),
    ("[vehicle.battery]\ncritical_voltage = 15.0\n", "vehicle.battery"),
    ("[vehicle]\nwings = 2\n", "vehicle.wings"),
    ("[links.fc]\nurl = 'http://x'\n", "links.fc.url"),
    ("[links.servo]\nmotor_id = 40\n", "links.servo.motor_id"),
    ("[links.servo]\ninterface = 'pcan'\n", "links.servo.interface"),
    ("[zenoh]\nmulticast_scouting = " + ENABLED + "\n", "zenoh.multicast_scouting"),
    ("[zenoh]\nmode = 'client'\n", "zenoh"),
    ("[zenoh]\nvehicle_id = 'a/b'\n", "zenoh.vehicle_id"),
    ("[controllers.mpc]\nhorizon = 1\n", "controllers.mpc.horizon"),
    ("[controllers.mpc]\nr = [0.0, 1.0]\n", "controllers.mpc"),
    ("[loop]\nrolling_rate = nan\n", "loop.rolling_rate"),
])
def test_bad_values_refused_with_path(tmp_path: Path, snippet: str, path: str) -> None:
    with pytest.raises(ConfigError) as e:
        load_config(_write(tmp_path, BASE + "[links]\n" + snippet))
    assert path in _paths(e.value), e.value.problems


def test_every_problem_reported_at_once(tmp_path: Path) -> None:
    text = BASE + "[links]\n[vehicle]\nmass = -1\n[vehicle.wheel]\ngear_ratio = 0\nfoo = 1\n"
    with pytest.raises(ConfigError) as e:
        load_config(_write(tmp_path, text))
    assert {"vehicle.mass", "vehicle.wheel.gear_ratio", "vehicle.wheel.foo"} <= set(
        _paths(e.value))


def test_missing_sections(tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as e:
        load_config(_write(tmp_path, "[zenoh]\n"))
    assert {"vehicle", "links"} <= set(_paths(e.value))


def test_syntax_error_names_line(tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as e:
        load_config(_write(tmp_path, "[vehicle]\nmass = 1.5\nname = \n"))
    assert "line 3" in str(e.value)


def test_include_problems(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not found"):
        load_config(_write(tmp_path, 'include = ["nope.toml"]\n'))
    with pytest.raises(ConfigError, match="includes itself"):
        load_config(_write(tmp_path, 'include = ["c.toml"]\n'))
    with pytest.raises(ConfigError, match="include"):
        load_config(_write(tmp_path, "include = 3\n"))
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "absent.toml")


def test_local_file_overrides_include(tmp_path: Path) -> None:
    cfg = load_config(_write(tmp_path, BASE + "[links]\n[vehicle]\nmass = 1.7\n"))
    assert cfg.vehicle.mass == 1.7
    assert cfg.vehicle.geometry.wheel_radius == 0.18  # from the include


def test_frozen(sim_config) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(Exception, match="frozen"):
        sim_config.vehicle.mass = 2.0  # type: ignore[misc]


def test_parse_config_dict() -> None:
    with pytest.raises(ConfigError) as e:
        parse_config({"vehicle": {"mass": 0}, "links": {}})
    assert _paths(e.value) == ["vehicle.mass"]


def test_cli_check_good(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["config", "check", str(CONFIGS / "sim.toml")]) == 0
    assert "ok" in capsys.readouterr().out


def test_cli_check_bad_copy(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # the issue's own check: a copy of sim.toml with vehicle.mass = -1
    for f in ("sim.toml", "roller-quadrotor.toml"):
        shutil.copy(CONFIGS / f, tmp_path / f)
    p = tmp_path / "sim.toml"
    p.write_text(p.read_text() + "\n[vehicle]\nmass = -1\n")
    assert main(["config", "check", str(p)]) == 1
    out = capsys.readouterr().out.splitlines()
    assert any("vehicle.mass" in line for line in out), out


def test_cli_check_copy_elsewhere_falls_back_to_bundled(tmp_path: Path) -> None:
    p = tmp_path / "mine.toml"
    p.write_text((CONFIGS / "sim.toml").read_text())
    assert main(["config", "check", str(p)]) == 0


def test_cli_check_json_and_exit_code(tmp_path: Path) -> None:
    p = _write(tmp_path, BASE + "[links]\n[vehicle]\nmass = -1\n")
    r = subprocess.run([sys.executable, "-m", "rqd", "config", "check", "--json", str(p)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 1
    assert '"path": "vehicle.mass"' in r.stdout


def test_cli_bad_usage() -> None:
    with pytest.raises(SystemExit) as e:
        main(["config", "check"])
    assert e.value.code == 2
    assert main([]) == 2
