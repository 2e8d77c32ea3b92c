"""Presets load, overrides are typed and checked, the resolved config round-trips."""

import pytest

from model.config import ConfigError, config_from_dict, dump_toml, load_config, parse_override


def test_paper_preset_holds_the_papers_numbers():
    c = load_config("paper")
    assert (c.model.backbone, c.data.raster_px, c.model.rff_dim) == ("resnet50", 480, 1024)
    assert c.model.spec_norm_bound == 2.65
    assert (c.stage2.lambda_gp, c.stage2.lambda_nn) == (35.0, 2.8)
    assert (c.stage1.temperature, c.stage2.temperature) == (1.0, 1.25)
    assert (c.model.w_sngp, c.model.w_het) == (0.1, 0.2)
    assert c.stage2.momentum == 0.9 and c.stage2.patience == 15
    # learning rate per data fraction (paper appendix): 100 % 0.02, 50 % 5e-4, 10 % 1e-4
    assert [c.stage2.resolved_lr(f) for f in (1.0, 0.5, 0.1)] == [0.02, 0.0005, 0.0001]


def test_overrides_are_typed():
    c = load_config("cpu-small", ["stage2.lr=0.01", "run.amp=true", "stage1.rule_sets=stop",
                                  "model.name=covernet", "data.train_city=boston", "stage2.epochs=2"])
    assert c.stage2.lr == 0.01 and c.stage2.resolved_lr(0.1) == 0.01
    assert c.run.amp is True and c.stage1.rule_sets == ["stop"]
    assert c.model.head == "softmax" and not c.model.uses_prior
    assert c.stage2.epochs == 2 and isinstance(c.stage2.epochs, int)
    assert parse_override('stage1.rule_sets=["stop", "drivability"]')[2] == ["stop", "drivability"]


@pytest.mark.parametrize("override, message", [
    ("model.nme=3", "unknown config key model.nme"),
    ("modl.name=x", "unknown config section 'modl'"),
    ("model.hidden_dim=abc", "model.hidden_dim: expected int"),
    ("model.name=resnet", "unknown model 'resnet'"),
    ("stage1.mode=both", "stage1.mode must be"),
    ("data.fraction=0", "data.fraction must be in"),
    ("lr=3", "must look like section.key=value"),
])
def test_bad_overrides_name_the_problem(override, message):
    with pytest.raises(ConfigError, match=message):
        load_config("cpu-small", [override])


def test_unknown_preset():
    with pytest.raises(ConfigError, match="unknown preset 'huge'; choose one of cpu-small, paper"):
        load_config("huge")


def test_resolved_config_round_trips(tmp_path):
    c = load_config("paper", ["stage2.lambda_gp=10", "run.seed=7"])
    assert config_from_dict(c.to_dict()) == c
    path = tmp_path / "resolved.toml"
    path.write_text(dump_toml(c))
    again = load_config(str(path))
    assert again.to_dict() | {"preset": "x"} == c.to_dict() | {"preset": "x"}
