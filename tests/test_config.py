import re

import pytest

from foldrl.config import ConfigError, config_to_dict, parse_config
from foldrl.settings import COLLECT_PRESETS, CollectConfig


def test_parse_nested_typed_values_and_presets():
    cfg = parse_config(
        CollectConfig(),
        ["--preset=cpu", "--env.towel_size=0.25", "--grid.scales=2,1.5,1", "--progress=false", "--size", "40"],
        COLLECT_PRESETS,
    )
    assert cfg.env.resolution == 64 and cfg.env.towel_size == 0.25
    assert cfg.grid.scales == (2.0, 1.5, 1.0) and cfg.progress is False and cfg.size == 40
    assert CollectConfig().env.resolution == 200  # defaults untouched
    d = config_to_dict(cfg)
    assert d["grid"]["scales"] == [2.0, 1.5, 1.0] and d["env"]["backend"] == "ideal"


@pytest.mark.parametrize(
    "argv, match",
    [
        (["--env.resolutoin=64"], "unknown config key --env.resolutoin"),
        (["--size=many"], "--size='many' is not a valid int"),
        (["--progress=maybe"], "not a valid bool"),
        (["--preset=huge"], "unknown preset 'huge'"),
        (["size=3"], "settings are given as --key=value"),
        (["--env=3"], "is a group of settings"),
    ],
)
def test_bad_input_names_the_bad_value(argv, match):
    with pytest.raises(ConfigError, match=match):
        parse_config(CollectConfig(), argv, COLLECT_PRESETS)


def test_help_lists_the_values_a_run_would_use(capsys):
    with pytest.raises(SystemExit) as stop:
        parse_config(CollectConfig(), ["--help", "--preset=cpu", "--size=40"], COLLECT_PRESETS, prog="collect.py")
    assert stop.value.code == 0
    out = capsys.readouterr().out
    assert "\n  paper\n  cpu\n" in out  # the presets (no descriptions given here)
    assert re.search(r"\n  --env.resolution=64 +image side", out) and re.search(r"\n  --size=40 +transitions", out)
    with pytest.raises(ConfigError, match="unknown config key --sizes"):  # a bad flag is named even beside --help
        parse_config(CollectConfig(), ["--help", "--sizes=40"], COLLECT_PRESETS)


def test_help_explains_every_setting_and_preset_and_hides_what_the_recipe_sets(capsys):
    from foldrl.settings import EXPERIMENT_FIXED, PRESET_HELP, PRESETS, ExperimentConfig

    with pytest.raises(SystemExit):
        parse_config(ExperimentConfig(), ["--help"], PRESETS, preset_help=PRESET_HELP, fixed=EXPERIMENT_FIXED)
    text = capsys.readouterr().out
    settings = [line for line in text.splitlines() if line.startswith("  --")]
    undescribed = [line for line in settings if "  " not in line.strip()]
    assert settings and not undescribed, undescribed  # every key has its description
    assert "--train.steps=20000" in text and "gradient steps" in text
    for name in PRESETS:
        assert f"  {name:<10} {PRESET_HELP[name]}" in text
    assert "--train.out=" not in text and "--train.dataset=" not in text
    with pytest.raises(ConfigError, match=r"--train.out cannot be set here: .*set --out"):
        parse_config(ExperimentConfig(), ["--train.out=x"], PRESETS, fixed=EXPERIMENT_FIXED)
    with pytest.raises(ConfigError, match=r"unknown config key --train.stpes \(in train\); did you mean --train.steps"):
        parse_config(ExperimentConfig(), ["--train.stpes=3"], PRESETS)
