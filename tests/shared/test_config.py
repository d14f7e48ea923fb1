"""Tests of shared.config: frozen configs validated on load; errors name the file and field."""

from __future__ import annotations

import math
from pathlib import Path

import msgspec
import pytest

from shared.config import (
    DEFAULT_SUBJECT,
    TERRAIN_CODES,
    TERRAIN_TAGS,
    ControllerConfig,
    CourseConfig,
    DeviceConfig,
    MotorConfig,
    Segment,
    SimConfig,
    SubjectConfig,
    Terrain,
    TunerConfig,
    ZenohConfig,
    convert,
    default_course,
    load_toml,
    to_toml_dict,
)
from shared.errors import ConfigError, NegdampError
from shared.transport import zenoh_config

SUBJECT_OK = 'subject_id = "S1"\nheight_m = 1.73\nmass_kg = 65.8\n'
COURSE_HEAD = 'name = "test_course"\ntransition_s = 1.5\n'


def segment(terrain: str = "level", duration_s: str = "10.0", extra: str = "") -> str:
    return f'\n[[segments]]\nterrain = "{terrain}"\nduration_s = {duration_s}\n{extra}'


def write(tmp_path: Path, text: str, name: str = "cfg.toml") -> Path:
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


# --- defaults


def test_default_controller_config_follows_the_paper() -> None:
    c = ControllerConfig()
    assert c.loop_hz == 500.0  # BeagleBone Black at 500 Hz (§II-D)
    assert c.filter_cutoff_hz == 4.0  # §II-A
    assert (c.beta_min, c.beta_max) == (1.0, 2.5)  # §II-B
    assert c.beta_fixed == 2.3  # treadmill protocol (§II-C)
    assert 0.0 < c.torque_limit_nm <= 32.0  # never above the motor's peak (§II-D)
    assert c.torque_slew_nm_per_s > 0.0
    assert c.angle_min_rad < 0.0 < c.angle_max_rad


def test_default_subject_is_the_paper_s_mean_subject() -> None:
    """§II-C: 1.73 ± 0.10 m, 65.8 ± 6.4 kg; and valid as a subject file would be."""
    assert (DEFAULT_SUBJECT.height_m, DEFAULT_SUBJECT.mass_kg) == (1.73, 65.8)
    assert convert(msgspec.to_builtins(DEFAULT_SUBJECT), SubjectConfig, source="x") == (
        DEFAULT_SUBJECT
    )


def test_terrain_codes_index_every_terrain_in_declaration_order() -> None:
    """The wire's terrain code is an index into TERRAIN_CODES (Truth.terrain, TunerWindow)."""
    assert list(TERRAIN_CODES) == list(Terrain)
    assert [TERRAIN_CODES.index(t) for t in Terrain] == list(range(len(Terrain)))
    assert TERRAIN_CODES[1] is Terrain.LEVEL  # code 1 in every recording so far
    assert set(TERRAIN_TAGS) == set(TERRAIN_CODES)


def test_default_configs_construct() -> None:
    m = MotorConfig()
    assert m.reduction == 9.0
    assert m.peak_torque_nm == 32.0
    assert m.exo_mass_kg == 4.4
    t = TunerConfig()
    assert t.window_s == 2.0
    assert (t.beta_min, t.beta_max) == (1.0, 2.5)
    s = SimConfig()
    assert s.controller == ControllerConfig()
    assert s.motor == MotorConfig()
    subj = SubjectConfig(subject_id="S1", height_m=1.73, mass_kg=65.8)
    assert subj.neural_delay_s > 0.0
    course = CourseConfig(name="c", segments=[Segment(terrain=Terrain.LEVEL, duration_s=10.0)])
    assert course.duration_s == 10.0


def test_configs_are_frozen() -> None:
    c = ControllerConfig()
    with pytest.raises(AttributeError):
        c.beta_max = 5.0  # type: ignore[misc]


@pytest.mark.parametrize(
    "cfg",
    [
        ControllerConfig(),
        MotorConfig(),
        TunerConfig(),
        SimConfig(),
        SubjectConfig(subject_id="S1", height_m=1.73, mass_kg=65.8),
        default_course(),
    ],
    ids=lambda c: type(c).__name__,
)
def test_defaults_round_trip_through_validation(cfg: msgspec.Struct) -> None:
    back = convert(to_toml_dict(cfg), type(cfg), source="test")
    assert back == cfg


def test_controller_cross_field_checks() -> None:
    with pytest.raises(ValueError, match="beta_min"):
        ControllerConfig(beta_min=2.0, beta_max=1.0, beta_fixed=1.5)
    with pytest.raises(ValueError, match="beta_fixed"):
        ControllerConfig(beta_fixed=3.0)


# --- valid files


def test_load_valid_subject(tmp_path: Path) -> None:
    s = load_toml(write(tmp_path, SUBJECT_OK), SubjectConfig)
    assert s == SubjectConfig(subject_id="S1", height_m=1.73, mass_kg=65.8)


def test_load_subject_with_integer_mass(tmp_path: Path) -> None:
    s = load_toml(
        write(tmp_path, 'subject_id = "S2"\nheight_m = 1.8\nmass_kg = 70\n'), SubjectConfig
    )
    assert s.mass_kg == 70.0


def test_load_valid_course(tmp_path: Path) -> None:
    text = COURSE_HEAD + segment("level", "12.0", "speed_m_s = 1.3\n") + segment("stair_ascent")
    c = load_toml(write(tmp_path, text), CourseConfig)
    assert [s.terrain for s in c.segments] == [Terrain.LEVEL, Terrain.STAIR_ASCENT]
    assert c.segments[0].speed_m_s == 1.3
    assert c.duration_s == 22.0


def test_load_accepts_str_path(tmp_path: Path) -> None:
    s = load_toml(str(write(tmp_path, SUBJECT_OK)), SubjectConfig)
    assert s.subject_id == "S1"


# --- invalid subject files

_BAD_SUBJECTS = {
    "missing_mass": ('subject_id = "S1"\nheight_m = 1.73\n', "mass_kg"),
    "negative_height": ('subject_id = "S1"\nheight_m = -1.7\nmass_kg = 65.8\n', "height_m"),
    "nan_mass": ('subject_id = "S1"\nheight_m = 1.73\nmass_kg = nan\n', "mass_kg"),
    "inf_mass": ('subject_id = "S1"\nheight_m = 1.73\nmass_kg = inf\n', "mass_kg"),
    "neg_inf_mass": ('subject_id = "S1"\nheight_m = 1.73\nmass_kg = -inf\n', "mass_kg"),
    "unknown_field": (SUBJECT_OK + "heigth_m = 1.73\n", "heigth_m"),
    "string_mass": ('subject_id = "S1"\nheight_m = 1.73\nmass_kg = "65.8"\n', "mass_kg"),
    "bool_mass": ('subject_id = "S1"\nheight_m = 1.73\nmass_kg = true\n', "mass_kg"),
    "nan_optional": (SUBJECT_OK + "neural_delay_s = nan\n", "neural_delay_s"),
    "fraction_above_one": (SUBJECT_OK + "adaptation = 1.5\n", "adaptation"),
    "bad_id": ('subject_id = "has spaces"\nheight_m = 1.73\nmass_kg = 65.8\n', "subject_id"),
    "absurd_height": ('subject_id = "S1"\nheight_m = 17.3\nmass_kg = 65.8\n', "height_m"),
}


@pytest.mark.parametrize(("text", "field"), _BAD_SUBJECTS.values(), ids=_BAD_SUBJECTS.keys())
def test_invalid_subject_names_field_and_file(tmp_path: Path, text: str, field: str) -> None:
    p = write(tmp_path, text, "subject.toml")
    with pytest.raises(ConfigError) as exc:
        load_toml(p, SubjectConfig)
    msg = str(exc.value)
    assert field in msg
    assert str(p) in msg
    assert isinstance(exc.value, NegdampError)


# --- invalid course files

_BAD_COURSES = {
    "unknown_terrain": (COURSE_HEAD + segment("swimming"), "terrain"),
    "negative_duration": (COURSE_HEAD + segment() + segment("level", "-5.0"), "duration_s"),
    "nan_duration": (COURSE_HEAD + segment("level", "nan"), "duration_s"),
    "unknown_key": (COURSE_HEAD + segment("level", "10.0", "sped_m_s = 1.0\n"), "sped_m_s"),
    "shorter_than_transition": (
        COURSE_HEAD + segment() + segment("stair_descent", "1.0"),
        "duration_s",
    ),
    "speed_too_high": (COURSE_HEAD + segment("level", "10.0", "speed_m_s = 9.0\n"), "speed_m_s"),
    "unknown_top_level_key": (COURSE_HEAD + "loops = 3\n" + segment(), "loops"),
    "no_segments": (COURSE_HEAD + "segments = []\n", "segments"),
    "missing_terrain": (COURSE_HEAD + "\n[[segments]]\nduration_s = 10.0\n", "terrain"),
    "bad_direction": (COURSE_HEAD + segment("turn", "4.0", 'direction = "up"\n'), "direction"),
}


@pytest.mark.parametrize(("text", "field"), _BAD_COURSES.values(), ids=_BAD_COURSES.keys())
def test_invalid_course_names_field_and_file(tmp_path: Path, text: str, field: str) -> None:
    p = write(tmp_path, text, "course.toml")
    with pytest.raises(ConfigError) as exc:
        load_toml(p, CourseConfig)
    msg = str(exc.value)
    assert field in msg
    assert str(p) in msg


def test_short_segment_error_says_which_segment(tmp_path: Path) -> None:
    p = write(tmp_path, COURSE_HEAD + segment() + segment("stair_descent", "1.0"), "course.toml")
    with pytest.raises(ConfigError, match=r"segments\[1\]"):
        load_toml(p, CourseConfig)


def test_bad_segment_error_says_which_segment(tmp_path: Path) -> None:
    p = write(tmp_path, COURSE_HEAD + segment() + segment("level", "-5.0"), "course.toml")
    with pytest.raises(ConfigError, match=r"segments\[1\]\.duration_s"):
        load_toml(p, CourseConfig)


# --- invalid controller / sim files

_BAD_CONTROLLERS = {
    "torque_above_motor_peak": ("torque_limit_nm = 40.0\n", "torque_limit_nm"),
    "nan_torque_limit": ("torque_limit_nm = nan\n", "torque_limit_nm"),
    "inf_slew": ("torque_slew_nm_per_s = inf\n", "torque_slew_nm_per_s"),
    "beta_bounds_inverted": ("beta_min = 2.0\nbeta_max = 1.0\nbeta_fixed = 1.5\n", "beta_min"),
    "cutoff_above_nyquist": ("loop_hz = 60.0\nfilter_cutoff_hz = 40.0\n", "filter_cutoff_hz"),
}


@pytest.mark.parametrize(("text", "field"), _BAD_CONTROLLERS.values(), ids=_BAD_CONTROLLERS.keys())
def test_invalid_controller_names_field_and_file(tmp_path: Path, text: str, field: str) -> None:
    p = write(tmp_path, text, "controller.toml")
    with pytest.raises(ConfigError) as exc:
        load_toml(p, ControllerConfig)
    assert field in str(exc.value)
    assert str(p) in str(exc.value)


def test_nested_sim_config_error_names_the_path(tmp_path: Path) -> None:
    p = write(tmp_path, "seed = 3\n[controller]\ntorque_limit_nm = 40.0\n", "sim.toml")
    with pytest.raises(ConfigError, match=r"controller\.torque_limit_nm"):
        load_toml(p, SimConfig)


def test_nested_sim_config_loads(tmp_path: Path) -> None:
    p = write(tmp_path, "seed = 3\n[motor]\nexo_mass_kg = 3.0\n", "sim.toml")
    cfg = load_toml(p, SimConfig)
    assert cfg.seed == 3
    assert cfg.motor.exo_mass_kg == 3.0
    assert cfg.controller == ControllerConfig()


# --- files that are not configs


def test_not_toml_names_file(tmp_path: Path) -> None:
    p = write(tmp_path, "this is = = not toml [", "garbage.toml")
    with pytest.raises(ConfigError) as exc:
        load_toml(p, SubjectConfig)
    assert str(p) in str(exc.value)


def test_binary_file_names_file(tmp_path: Path) -> None:
    p = tmp_path / "binary.toml"
    p.write_bytes(b"\xff\xfe\x00\x81garbage")
    with pytest.raises(ConfigError) as exc:
        load_toml(p, SubjectConfig)
    assert str(p) in str(exc.value)


def test_missing_file_names_file(tmp_path: Path) -> None:
    p = tmp_path / "does_not_exist.toml"
    with pytest.raises(ConfigError) as exc:
        load_toml(p, SubjectConfig)
    assert str(p) in str(exc.value)


def test_directory_instead_of_file_names_it(tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as exc:
        load_toml(tmp_path, SubjectConfig)
    assert str(tmp_path) in str(exc.value)


# --- the packaged default course


def test_default_course() -> None:
    c = default_course()
    assert isinstance(c, CourseConfig)
    assert math.isclose(c.duration_s, 90.0, abs_tol=1e-9)  # the paper's 90 s route (§II-C)
    terrains = {s.terrain for s in c.segments}
    assert {Terrain.LEVEL, Terrain.STAIR_ASCENT, Terrain.STAIR_DESCENT, Terrain.TURN} <= terrains
    level_speeds = {s.speed_m_s for s in c.segments if s.terrain is Terrain.LEVEL}
    assert len(level_speeds) >= 2  # variations in walking speed
    assert all(s.duration_s >= c.transition_s for s in c.segments)


def test_zenoh_shared_memory_is_off_unless_asked(tmp_path: Path) -> None:
    """Off by default, also over a Zenoh file that turns it on (it left /dev/shm segments behind
    exiting processes); a configuration that asks for it gets it."""
    on = tmp_path / "zenoh.json5"
    on.write_text("{ transport: { shared_memory: { enabled: true } } }\n")
    for cfg in (ZenohConfig(), ZenohConfig(config_file=str(on))):
        assert zenoh_config(cfg).get_json("transport/shared_memory/enabled") == "false"
    asked = ZenohConfig(shared_memory=True)
    assert zenoh_config(asked).get_json("transport/shared_memory/enabled") == "true"


def test_a_device_s_initial_beta_outside_its_controller_s_bounds_is_refused() -> None:
    with pytest.raises(msgspec.ValidationError, match="beta_initial"):
        msgspec.convert({"beta_initial": 5.0}, DeviceConfig)
    ok = msgspec.convert({"beta_initial": 1.2, "controller": {"beta_min": 1.1}}, DeviceConfig)
    assert ok.beta_initial == 1.2
