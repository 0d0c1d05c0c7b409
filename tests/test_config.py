from pathlib import Path

import pytest

from rt_estimator.estimation.config import ConfigError, EstimatorConfig, load_config

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "estimator.toml"


def test_defaults_are_safe():
    c = load_config(None)
    assert c.key == "lpm/*/markers" and c.recording.dir is None
    opts = c.bus.options()
    assert opts.connect == ("tcp/127.0.0.1:7447",) and opts.listen == ()


def test_example_config_decodes_into_types():
    c = load_config(EXAMPLE)
    assert isinstance(c, EstimatorConfig)
    assert c.model == "recordings/model.npz"
    assert c.geometry_of("gripper-L").b_mm == 20.0
    assert c.geometry_of("other").t_mm == 15.0


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("nmae = 'typo'", "nmae"),
        ("gap_frames = 'twelve'", "gap_frames"),
        ("[geometry]\nb_mm = 'wide'", "b_mm"),
        ("[recording\n", "not valid TOML"),
    ],
)
def test_bad_configs_say_what_is_wrong(tmp_path, text, needle):
    p = tmp_path / "c.toml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=needle):
        load_config(p)


def test_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "nope.toml")


def test_the_example_config_shows_every_setting_at_its_default():
    """The example is the reference: every field appears, and with its default value."""
    text = EXAMPLE.read_text()
    example, default = load_config(EXAMPLE), load_config(None)
    marked = {"model", "geometry_by_pouch"}  # marked "(no default)" / "(not a default)"
    for field in EstimatorConfig.__struct_fields__:
        assert f"{field} =" in text or f"[{field}" in text, f"{field} is not in the example"
        if field not in marked:
            assert getattr(example, field) == getattr(default, field), field
