"""eve-eval --sampling: stochastic candidate sampling options reach the config, bad ones are one-line errors."""

from __future__ import annotations

import pytest

from eve_gym.cli import eval as cli
from eve_gym.eval.preflight import ConfigError


def test_sampling_flag_reaches_the_config_and_is_off_by_default():
    assert cli.resolve(cli.EvalArgs(preset="smoke")).sampling == ()
    cfg = cli.resolve(cli.EvalArgs(preset="smoke", sampling=("temperature=1.5", "mix=0.5", "mix_steps=3")))
    assert cfg.sampling == ("temperature=1.5", "mix=0.5", "mix_steps=3")


@pytest.mark.parametrize(("spec", "match"), [("temperature=0", "temperature"), ("mix=2", "mix"),
                                             ("heat=1", "KEY=VALUE"), ("mix_steps=x", "mix_steps")])
def test_bad_sampling_options_are_refused_naming_the_field(spec, match):
    with pytest.raises(ConfigError, match=f"--sampling: .*{match}"):
        cli.resolve(cli.EvalArgs(preset="smoke", sampling=(spec,)))
