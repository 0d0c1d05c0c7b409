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


# ---- issue 17: every value in range, every rule between values, the key named ----------------


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("queue = -1", "`queue` = -1: expected `int` >= 1"),
        ("queue = 0", "`queue` = 0: expected `int` >= 1"),
        ("health_period_s = 0", "`health_period_s` = 0: expected `float` >= 0.05"),
        ("max_pouches = 0", "`max_pouches` = 0: expected `int` >= 1"),
        ("gap_frames = -3", "`gap_frames` = -3: expected `int` >= 0"),
        ("pose_frames = 0", "`pose_frames` = 0"),
        ("moved_mm = -1.0", "`moved_mm` = -1.0"),
        ("latency_budget_ms = 0", "`latency_budget_ms` = 0"),
        ("[geometry]\nb_mm = -20.0", "`geometry.b_mm` = -20.0: expected `float` > 0"),
        ("[geometry_by_pouch.L]\nr_mm = -1.0", "`geometry_by_pouch.L.r_mm` = -1.0"),
        ("pouches = ['ok', 'not ok']", "`pouches[1]` = 'not ok': expected `str` matching"),
        ("name = 'a/b'", "`name` = 'a/b'"),
        ("[recording]\nmax_mb = -1", "`recording.max_mb` = -1"),
        ("[recording]\nkeep_days = 0", "`recording.keep_days` = 0"),
        ("[bus]\nmode = 'bogus'", "`bus.mode` = 'bogus'"),
        ("[bus]\nconnect = ['127.0.0.1:7447']", "`bus.connect[0]`: endpoint '127.0.0.1:7447'"),
        ("[bus]\nlisten = ['tcp/127.0.0.1']", "`bus.listen[0]`"),
        ("[bus]\nzenoh_config = 'no-such.json5'", "`bus.zenoh_config` = 'no-such.json5'"),
        ("pouches = ['a', 'b']\nmax_pouches = 1", "`pouches` lists 2 ids but `max_pouches` = 1"),
        ("pouches = ['a', 'a']", "`pouches` lists a more than once"),
        ("pouches = ['a']\n[rest_height_mm]\nb = 0.1", "`rest_height_mm` names b, not in"),
        ("model = ''", "`model` is empty"),
    ],
)
def test_out_of_range_values_and_broken_rules_name_the_key_and_value(tmp_path, text, message):
    p = tmp_path / "c.toml"
    p.write_text(text)
    with pytest.raises(ConfigError) as err:
        load_config(p)
    assert str(err.value) == f"{p}: {message}" or message in str(err.value), str(err.value)


def test_values_flags_set_are_checked_too():
    import msgspec

    from rt_estimator.estimation.config import check_config

    c = msgspec.structs.replace(load_config(None), name="bad name")
    with pytest.raises(ConfigError, match="flags: `name` = 'bad name'"):
        check_config(c, "flags")
    assert check_config(load_config(EXAMPLE)) == load_config(EXAMPLE)


def test_threads_are_chosen_from_the_cores_unless_set(tmp_path):
    """The default leaves two cores to the bus and the estimating thread: 1 on 2 cores (where
    2 threads lost to 1), up to 4; a number given is taken as is."""
    from rt_estimator.estimation.config import kernel_threads

    assert load_config(None).threads == "auto"
    assert [kernel_threads("auto", c) for c in (1, 2, 3, 4, 6, 64)] == [1, 1, 1, 2, 4, 4]
    assert kernel_threads(3, 2) == 3
    assert 1 <= kernel_threads("auto") <= 4
    p = tmp_path / "c.toml"
    p.write_text("threads = 2")
    assert load_config(p).threads == 2
    p.write_text("threads = 'many'")
    with pytest.raises(ConfigError, match="threads"):
        load_config(p)
