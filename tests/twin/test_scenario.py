"""Scenario files: defaults, the shipped set, and clear errors for bad files."""

from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cellctl.twin.scenario import FAULT_KINDS, Scenario, ScenarioError, load_scenario, parse_scenario

SCENARIOS = Path(__file__).resolve().parents[2] / "config" / "scenarios"


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "s.toml"
    p.write_text(text, encoding="utf-8")
    return p


def test_empty_file_is_the_default(tmp_path: Path) -> None:
    s = load_scenario(_write(tmp_path, ""))
    assert s == Scenario()
    assert s.scenario.groups == 8 and s.stack.crunch == 0.3 and s.cameras.resolution == (1280, 1024)
    assert s.lighting.texture == "printed" and s.laser.grid == (7, 7) and s.robot.model == "ur10e"
    assert s.stack.group_size_m == (0.90, 0.60, 0.12) and s.faults == ()


def test_default_file_matches_the_defaults() -> None:
    assert load_scenario(SCENARIOS / "default.toml") == Scenario()


def test_every_shipped_scenario_loads_and_each_fault_kind_has_one() -> None:
    files = sorted(SCENARIOS.glob("*.toml"))
    loaded = {f.stem: load_scenario(f) for f in files}
    assert {"default", "hard"} <= loaded.keys()
    for kind in FAULT_KINDS:
        assert kind in loaded, f"no scenario file for fault kind {kind}"
        assert [f.kind for f in loaded[kind].faults] == [kind]
    hard = loaded["hard"]
    assert hard.stack.crunch >= 0.5 and hard.stack.yaw_deg != 0 and hard.stack.lean_m > 0.003
    assert hard.lighting.texture == "printed" and hard.lighting.flicker > 0.1
    assert hard.cameras.bump_deg > 0 and hard.cameras.bump_after_group >= 0


def test_models_are_frozen() -> None:
    s = Scenario()
    with pytest.raises(Exception, match="frozen"):
        s.stack.crunch = 0.5  # type: ignore[misc]


@pytest.mark.parametrize(
    ("text", "key", "reason"),
    [
        ("[stack]\ncrunch = 0.9\n", "stack.crunch", "less than or equal to 0.8"),
        ("[stack]\ncrunsh = 0.2\n", "stack.crunsh", "unknown key"),
        ("[stak]\ncrunch = 0.2\n", "stak", "unknown key"),
        ("[scenario]\ngroups = 0\n", "scenario.groups", "greater than or equal to 1"),
        ("[scenario]\ngroups = 21\n", "scenario.groups", "less than or equal to 20"),
        ("[stack]\nyaw_deg = 20\n", "stack.yaw_deg", "less than or equal to 15"),
        ("[cameras]\nnoise_sigma = -1\n", "cameras.noise_sigma", "greater than or equal to 0"),
        ("[cameras]\nnoise_sigma = 25\n", "cameras.noise_sigma", "less than or equal to 20"),
        ("[lighting]\ntexture = 'glossy'\n", "lighting.texture", "'plain', 'kraft' or 'printed'"),
        ("[robot]\nmodel = 'ur3'\n", "robot.model", "ur10e"),
        ("[laser]\ngrid = [7]\n", "laser.grid", "too few items"),
        ("[laser]\ngrid = [7, 7, 7]\n", "laser.grid", "at most 2 items"),
        ("[stack]\ngap_width_m = 'wide'\n", "stack.gap_width_m", "valid number"),
        ("[[faults]]\nkind = 'meteor'\nat_s = 1\n", "faults[0].kind", "plc_drop"),
        ("[[faults]]\nkind = 'plc_drop'\n", "faults[0]", "exactly one of at_s or at_state"),
        ("[[faults]]\nkind = 'plc_drop'\nat_s = 1\nat_state = 'insert'\n", "faults[0]", "exactly one of"),
        ("[[faults]]\nkind = 'plc_drop'\nat_state = 'dancing'\n", "faults[0].at_state", "laser_scan"),
        ("[[faults]]\nat_s = 1\n", "faults[0].kind", "required key missing"),
        ("[[faults]]\nkind = 'tof_fail'\nat_s = 1\nwhen = 2\n", "faults[0].when", "unknown key"),
        ("[stack]\ngap_offset_m = 0.7\n", "stack", "exceeds the front face width"),
        ("[cameras]\ncount = 3\nfocal_px = [1000.0]\n", "cameras", "focal_px has 1 entries"),
    ],
)
def test_bad_values_name_file_key_and_reason(tmp_path: Path, text: str, key: str, reason: str) -> None:
    p = _write(tmp_path, text)
    with pytest.raises(ScenarioError) as ei:
        load_scenario(p)
    msg = str(ei.value)
    assert isinstance(ei.value, ValueError)
    line = next((ln for ln in msg.splitlines() if ln.startswith(f"{p}: {key}: ")), None)
    assert line is not None, msg
    assert reason in line, msg


def test_every_problem_is_listed_at_once(tmp_path: Path) -> None:
    p = _write(
        tmp_path,
        "[stack]\ncrunch = 2\nyaw_deg = 99\nbogus = 1\n[lighting]\ntexture = 'x'\n[[faults]]\nkind = 'plc_drop'\n",
    )
    with pytest.raises(ScenarioError) as ei:
        load_scenario(p)
    keys = [k for k, _ in ei.value.problems]
    assert keys == ["stack.crunch", "stack.yaw_deg", "stack.bogus", "lighting.texture", "faults[0]"]
    assert len(str(ei.value).splitlines()) == 5


def test_toml_syntax_error_and_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match=r"s\.toml: \(toml\): .*line 2"):
        load_scenario(_write(tmp_path, "[stack]\ncrunch = = 0.3\n"))
    with pytest.raises(ScenarioError, match=r"nope\.toml: \(file\): cannot read"):
        load_scenario(tmp_path / "nope.toml")


@settings(max_examples=40, deadline=None)
@given(
    crunch=st.floats(0.0, 0.8),
    groups=st.integers(1, 20),
    yaw=st.floats(-15.0, 15.0),
    sigma=st.floats(0.0, 20.0),
    texture=st.sampled_from(["plain", "kraft", "printed"]),
)
def test_valid_values_round_trip(crunch: float, groups: int, yaw: float, sigma: float, texture: str) -> None:
    data = {
        "scenario": {"groups": groups},
        "stack": {"crunch": crunch, "yaw_deg": yaw},
        "cameras": {"noise_sigma": sigma},
        "lighting": {"texture": texture},
    }
    s = parse_scenario(data)
    assert (s.stack.crunch, s.scenario.groups, s.stack.yaw_deg) == (crunch, groups, yaw)
    assert parse_scenario(s.model_dump(mode="json")) == s


@pytest.mark.parametrize("path", sorted(SCENARIOS.glob("*.toml")), ids=lambda p: p.stem)
def test_every_shipped_scenario_builds_a_working_world(path: Path) -> None:
    """World, one camera frame, one ToF capture and the judge, at reduced resolution (the same optics)."""
    import numpy as np

    from cellctl.twin.judge import InsertionJudge
    from cellctl.twin.render import render_camera
    from cellctl.twin.tof import render_tof
    from cellctl.twin.world import World

    data = load_scenario(path).model_dump(mode="json")
    cams = data["cameras"]
    cams["resolution"] = [160, 128]
    cams["focal_px"] = [f / 8 for f in cams["focal_px"]]
    data["tof"].update(resolution=[80, 60], focal_px=data["tof"]["focal_px"] / 8)
    w = World(parse_scenario(data, str(path)))
    w.set_digital_outputs(0b11)
    w.set_ptu(*w.aim_ptu(np.array(w.group_truth(w.n_groups).corner_m)))
    img, _ = render_camera(w, 0, 0.0, 1)
    assert img.shape == (128, 160) and 20 < img.mean() < 200
    depth, ir, _, _ = render_tof(w, 1)
    assert depth.shape == ir.shape == (60, 80)
    assert InsertionJudge(w).check(w.joints()) > 0  # the arm at home is clear of the bags
