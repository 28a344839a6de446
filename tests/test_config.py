"""Config resolution: presets, overrides, unknown keys with suggestions, pipeline.toml in sync."""
from __future__ import annotations

from pathlib import Path

import pytest

from pipeline.config import parse_set, render_toml, resolve_config
from schemas.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]


def test_pipeline_toml_is_the_rendered_defaults():
    # pipeline.toml documents every parameter; regenerate with `tfvpr-pipeline config > pipeline.toml`
    assert (ROOT / "pipeline.toml").read_text() == render_toml()


def test_pipeline_toml_loads_back_to_the_defaults():
    assert resolve_config(ROOT / "pipeline.toml") == resolve_config()


def test_variants_are_presets():
    assert resolve_config(variant="sptm").train.augment is False
    assert resolve_config(variant="sptm").expand.enabled is False
    assert resolve_config(variant="sptm+f").expand.enabled is True
    tf = resolve_config()
    assert tf.run.variant == "tfvpr" and tf.train.augment and tf.expand.enabled
    assert resolve_config(variant="supervised").temporal.source == "ground_truth"


def test_set_overrides_win_over_the_preset():
    conf = resolve_config(variant="sptm", overrides=["train.augment=true", "train.margin=0.5", "run.scheduler=tcp://h:1"])
    assert conf.train.augment is True and conf.train.margin == 0.5 and conf.run.scheduler == "tcp://h:1"


@pytest.mark.parametrize("item, match", [
    ("train.margn=0.1", "did you mean 'margin'"),
    ("trian.margin=0.1", "did you mean 'train'"),
    ("train.margin=-1", "train.margin"),
    ("train.margin", "section.key=value"),
    ("run.epochs=0", "run.epochs"),
    ("temporal.window=abc", "temporal.window"),
])
def test_bad_overrides_are_one_line_errors(item, match):
    with pytest.raises(ConfigError, match=match) as info:
        resolve_config(overrides=[item])
    assert "\n" not in str(info.value)


def test_bad_config_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[train]\nmargin = ")
    with pytest.raises(ConfigError, match="bad.toml"):
        resolve_config(bad)
    bad.write_text("[expand]\ntop_kk = 3\n")
    with pytest.raises(ConfigError, match="did you mean 'top_k'"):
        resolve_config(bad)
    with pytest.raises(ConfigError, match="not found"):
        resolve_config(tmp_path / "absent.toml")
    with pytest.raises(ConfigError, match="unknown variant"):
        resolve_config(variant="tfvrp")


def test_parse_set_reads_toml_values():
    assert parse_set("a.b=3") == {"a": {"b": 3}}
    assert parse_set("a.b=[1, 2]") == {"a": {"b": [1, 2]}}
    assert parse_set("a.b=hello") == {"a": {"b": "hello"}}
