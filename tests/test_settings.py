"""Config schema: shipped configs load; broken ones name file, key and reason."""

from __future__ import annotations

from pathlib import Path

import pytest

from cellctl.cli import main
from cellctl.faults import ConfigInvalid
from cellctl.settings import Settings, load_settings, problems_of

CONFIG = Path(__file__).resolve().parents[1] / "config"


@pytest.mark.parametrize("name", ["sim.toml", "cell.example.toml"])
def test_shipped_configs_are_valid(name: str, capsys: pytest.CaptureFixture[str]) -> None:
    s = load_settings(CONFIG / name)
    assert {c.id for c in s.cameras} == {"cam0", "cam1", "cam2"}
    assert s.recipes["bag-50kg"].code == 1 and "bag-25kg" in s.recipes
    assert main(["check-config", str(CONFIG / name)]) == 0
    assert capsys.readouterr().out.strip().endswith(": ok")


def test_settings_are_frozen() -> None:
    s = Settings()
    with pytest.raises(Exception):  # noqa: B017 - pydantic raises ValidationError on frozen assignment
        s.robot.host = "x"  # type: ignore[misc]


BROKEN = [
    ("[robot]\nspeeed = 1.0\n", "robot.speeed: unknown key"),
    ('[robot]\nmodel = "ur3"\n', "robot.model: Input should be"),
    ("[plc]\nport = 70000\n", "plc.port: Input should be less than or equal to 65535"),
    ("[plc]\npoll_period_s = -0.01\n", "plc.poll_period_s: Input should be greater than 0"),
    ("[plc.registers]\nstate = 0\n", "plc.registers: Value error, register 0 used by both commands and state"),
    ('[[cameras]]\nid = "cam0"\n', "cameras: camera-space manipulation needs at least 2 cameras, got 1"),
    ('[[cameras]]\nid = "cam0"\n[[cameras]]\nid = "cam0"\n', "cameras: camera ids must be unique"),
    ("[robot.io]\ngrid_laser_do = 0\n", "robot.io: Value error, digital outputs must be distinct"),
    ("[tool]\ncue_positions_m = [[0, 0, 0]]\n", "tool.cue_positions_m: at least 3 cues are needed"),
    ("[robot]\nhome_q_rad = [0, 0, 0, 0, 0]\n", "robot.home_q_rad"),
    ("[robot]\nhome_q_rad = [0, 0, 0, 0, 0, 9]\n", "robot.home_q_rad: joint angles must be within"),
    ("[ptu]\ntilt_limits_rad = [0.5, -1.0]\n", "ptu: Value error, tilt_limits_rad: lower limit"),
    ('[cell]\ndefault_recipe = "nope"\n', "cell.default_recipe 'nope' is not among the recipes"),
    ('[recipes.a]\ncode = 1\n[recipes.b]\ncode = 1\n[cell]\ndefault_recipe = "a"\n', "recipe codes must be unique"),
    ("[plc]\nheartbeat_timeout_s = 0.005\n", "heartbeat_timeout_s must be longer than poll_period_s"),
    ("robot = 3\n", "robot: Input should be a valid dictionary"),
    ("[robot\n", "(syntax): not valid TOML"),
]


@pytest.mark.parametrize(("text", "expected"), BROKEN, ids=[b[1][:40] for b in BROKEN])
def test_broken_config_names_the_problem(
    tmp_path: Path, text: str, expected: str, capsys: pytest.CaptureFixture[str]
) -> None:
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ConfigInvalid) as err:
        load_settings(f)
    lines = problems_of(err.value)
    assert any(line.startswith(f"{f}: ") and expected.replace("Value error, ", "") in line for line in lines), lines
    assert main(["check-config", str(f)]) == 2
    out = capsys.readouterr().out
    assert expected.replace("Value error, ", "") in out


def test_every_problem_is_reported_at_once(tmp_path: Path) -> None:
    f = tmp_path / "bad.toml"
    f.write_text('[robot]\nmodel = "ur3"\nfoo = 1\n[plc]\nport = 0\n')
    with pytest.raises(ConfigInvalid) as err:
        load_settings(f)
    assert len(problems_of(err.value)) == 3


def test_missing_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = tmp_path / "nope.toml"
    assert main(["check-config", str(f)]) == 2
    assert f"{f}: (file): cannot read" in capsys.readouterr().out


def test_recipe_dir_conflicts_with_inline(tmp_path: Path) -> None:
    (tmp_path / "recipes").mkdir()
    (tmp_path / "recipes" / "a.toml").write_text("code = 5\n")
    f = tmp_path / "c.toml"
    f.write_text('[cell]\nrecipes_dir = "recipes"\ndefault_recipe = "a"\n[recipes.a]\ncode = 4\n')
    with pytest.raises(ConfigInvalid, match=r"recipes\.a: defined both inline"):
        load_settings(f)


def test_recipe_by_code() -> None:
    s = load_settings(CONFIG / "sim.toml")
    assert s.recipe_by_code(2)[0] == "bag-25kg"
    assert s.recipe_by_code(0)[0] == s.cell.default_recipe
    with pytest.raises(KeyError, match="no recipe with code 9"):
        s.recipe_by_code(9)
