"""The guidance scale a checkpoint carries (card.json ``guidance_scale``) and how the stack resolves it."""

from __future__ import annotations

import json
import math

import pytest

from eve_gym.policies.cards import guidance_scale_of
from eve_gym.policies.configuration import DEFAULT_GUIDANCE_SCALE, GUIDANCE_SCALE_BY_FAMILY
from eve_gym.policies.factory import CHECKPOINT_DIR, available_checkpoints

CARDS = [n for n in available_checkpoints() if (CHECKPOINT_DIR / n / "card.json").is_file()]


class _Policy:
    def __init__(self, card=None, policy_type=None):
        self.card = card
        if policy_type is not None:
            self.config = type("Cfg", (), {"policy_type": policy_type})()


def test_family_scales_are_the_measured_ones():
    # flow guidance moves the sample about a third as far as DDIM guidance at equal scale (docs/diagnosis.md):
    # the flow results were measured at 7.5, every diffusion result at 2
    assert GUIDANCE_SCALE_BY_FAMILY == {"diffusion": 2.0, "flow_matching": 7.5}
    assert DEFAULT_GUIDANCE_SCALE == 2.0


@pytest.mark.parametrize("name", CARDS)
def test_every_shipped_card_carries_its_familys_scale(name):
    card = json.loads((CHECKPOINT_DIR / name / "card.json").read_text())
    assert card["guidance_scale"] == GUIDANCE_SCALE_BY_FAMILY[card["policy_type"]]


def test_card_value_wins_over_the_family_and_the_family_over_the_default():
    assert guidance_scale_of(_Policy({"guidance_scale": 4}, "flow_matching")) == (4.0, "card")
    assert guidance_scale_of(_Policy({}, "flow_matching")) == (7.5, "policy family flow_matching")
    assert guidance_scale_of(_Policy({"policy_type": "diffusion"})) == (2.0, "policy family diffusion")
    assert guidance_scale_of(_Policy({"type": "scripted"})) == (2.0, "default (no card, no policy family)")
    assert guidance_scale_of(_Policy(None, "sb3")) == (2.0, "default (no card, no policy family)")


@pytest.mark.parametrize("bad", [-1.0, math.nan, math.inf, "7.5", True, None])
def test_a_broken_card_scale_is_a_named_error(bad):
    with pytest.raises(ValueError, match="card.json `guidance_scale` must be a finite number >= 0"):
        guidance_scale_of(_Policy({"guidance_scale": bad}, "flow_matching"))


@pytest.mark.parametrize(
    "name, scale",
    [
        ("PickCube-v1-flow", 7.5),
        ("PickCube-v1-diffusion", 2.0),
        ("PutCubeOnPlate-v1-pixel-flow", 7.5),
        ("FetchPick-v1-flow", 7.5),
    ],
)
def test_loaded_checkpoints_resolve_their_card_scale(name, scale):
    from eve_gym.policies.factory import load_policy

    assert guidance_scale_of(load_policy(name)) == (scale, "card")


def test_trained_cards_get_their_familys_scale():
    from types import SimpleNamespace

    from torch import nn

    from eve_gym.training.train import TrainConfig, card_training_facts

    for family, scale in GUIDANCE_SCALE_BY_FAMILY.items():
        facts = card_training_facts(
            TrainConfig(policy_type=family),
            1,
            {"wall_s": 0.0, "history": []},
            SimpleNamespace(net=nn.Linear(2, 1)),
            "eve-train",
        )
        assert facts["guidance_scale"] == scale and facts["policy_type"] == family
