"""orthoskill-bench's presets are dataclasses: their values are the fields' defaults, shown by ``--help``."""

from __future__ import annotations

import copy
import dataclasses
import pickle

import draccus
import pytest

from orthoskill_bench.cli import main
from orthoskill_bench.config import (
    PRESETS,
    BenchConfig,
    FullConfig,
    SmokeConfig,
    base_key,
    config_hash,
    data_key,
    preset_class,
    training_key,
    warmup_data_key,
)

#: What each preset resolved to when its values were ``None`` placeholders filled from a dict (issue 28): hashes of
#: ``to_dict()`` (less the paths) and of the cache keys. A change here reruns, or re-downloads, everything cached.
#: (The runs' folder key took the data key in issue 38, so different demos keep their runs apart. Issue 39 added two
#: methods to every preset, which changes only the settings' hash.)
PINNED = {
    "quick": ("d2c16e87b454", "ca2abad4cf4c", "9e07e29c1b8b", "352e1a4cc65f", "0532bcd081ea"),
    "smoke": ("f00a73a3e4c7", "6f0aacc1e357", "e1df06b2b81e", "44b2bf9ef655", "15bccffc5823"),
    "full": ("d36f6b0deb75", "41d11962430b", "e5d41a0512f4", "9a323075be8b", "ea1797104abc"),
}


def help_text(capsys, *args: str) -> str:
    with pytest.raises(SystemExit) as exit_info:
        main([*args, "--help"])
    assert exit_info.value.code == 0
    return capsys.readouterr().out


def option_help(text: str, option: str) -> str:
    """The help of ``--option`` alone (up to the next option), on one line."""
    block = text.split(f"\n  --{option} ", 1)[1].split("\n  --", 1)[0]
    return " ".join(block.split())


@pytest.mark.parametrize("name", sorted(PINNED))
def test_each_preset_resolves_to_the_settings_it_had(name, tmp_path):
    cfg = BenchConfig(preset=name, workdir=tmp_path)
    assert (
        type(cfg) is PRESETS[name]
        and cfg.preset == name
        and PRESETS[name]().to_dict() == BenchConfig(preset=name).to_dict()
    )
    settings = {k: v for k, v in cfg.to_dict().items() if k not in ("workdir", "report_dir")}
    keys = (settings, data_key(cfg), warmup_data_key(cfg), base_key(cfg), training_key(cfg))
    assert tuple(config_hash(k) for k in keys) == PINNED[name], settings
    assert None not in settings.values()


def test_presets_are_dataclasses_whose_defaults_are_their_values():
    assert {"quick": BenchConfig, "smoke": SmokeConfig, "full": FullConfig} == PRESETS
    assert SmokeConfig().stage_steps == 10 and FullConfig().stage_steps == 3000 and BenchConfig().stage_steps == 800
    defaults = {f.name: f.default for f in dataclasses.fields(SmokeConfig)}
    assert defaults["stage_steps"] == 10 and defaults["preset"] == "smoke"
    # Python as the command line: a preset by name, then the fields given
    smoke = BenchConfig(preset="smoke", stage_steps=7)
    assert type(smoke) is SmokeConfig and (smoke.stage_steps, smoke.episodes) == (7, 3)
    assert BenchConfig(stage_steps=7).episodes == 50 and SmokeConfig().methods == BenchConfig().methods
    assert SmokeConfig().methods is not SmokeConfig().methods  # (lists from factories, not one shared list)
    for cfg in (smoke, FullConfig()):
        assert copy.deepcopy(cfg) == cfg and pickle.loads(pickle.dumps(cfg)) == cfg
        assert type(dataclasses.replace(cfg, seed=1)) is type(cfg)
    with pytest.raises(ValueError, match="--preset must be one of"):
        BenchConfig(preset="huge")
    with pytest.raises(ValueError, match="SmokeConfig holds the 'smoke' preset"):
        SmokeConfig(preset="full")


def test_the_command_line_picks_the_preset_class():
    assert preset_class([]) is BenchConfig and preset_class(["--stage_steps=5"]) is BenchConfig
    assert preset_class(["--preset=smoke"]) is SmokeConfig and preset_class(["--preset", "full"]) is FullConfig
    assert preset_class(["--preset=smoke", "--preset=full"]) is FullConfig  # the last wins, as in argparse
    with draccus.config_type("yaml"):
        args = ["--preset=full", "--stage_steps=5000"]
        cfg = draccus.parse(preset_class(args), args=args)
    assert type(cfg) is FullConfig and cfg.to_dict() == {**FullConfig().to_dict(), "stage_steps": 5000}


def test_help_shows_each_presets_values(capsys):
    quick = help_text(capsys)
    for option, value in (("stage_steps", "800"), ("episodes", "50"), ("image_size", "32"), ("preset", "quick")):
        assert f"(default: {value})" in option_help(quick, option), option
    assert "lerobot-train steps per skill" in option_help(quick, "stage_steps")
    preset_fields = [f.name for f in dataclasses.fields(BenchConfig) if f.name != "report_dir"]
    for text in (quick, help_text(capsys, "--preset=full"), help_text(capsys, "--preset", "smoke")):
        for name in preset_fields:
            assert "(default: " in option_help(text, name) and "(default: None)" not in option_help(text, name), name
    smoke = help_text(capsys, "--preset=smoke")
    assert (
        "SmokeConfig" in smoke
        and option_help(smoke, "stage_steps") == "int lerobot-train steps per skill (default: 10)"
    )
    assert "(default: smoke)" in option_help(smoke, "preset") and "(default: 0.001)" in option_help(smoke, "lr")
    assert "(default: 3000)" in option_help(help_text(capsys, "--preset=full"), "stage_steps")


def test_an_unknown_preset_is_a_clear_error(capsys):
    assert main(["--preset=huge"]) == 2
    assert "--preset must be one of ['full', 'quick', 'smoke'], got 'huge'" in capsys.readouterr().err
