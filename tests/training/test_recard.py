"""eve-train recard (eve_gym/training/recard.py): settings that cannot apply are refused before any episode."""

from __future__ import annotations

import json

import pytest

from eve_gym.cli.train import main as train_main


def _checkpoint(tmp_path, policy_type: str):
    folder = tmp_path / "best"
    folder.mkdir()
    config = {"policy_type": policy_type, "scheduler": "ddim", "num_inference_steps": 10}
    (folder / "config.json").write_text(json.dumps(config))
    (folder / "card.json").write_text(json.dumps({"eval": {"episodes": 1, "seed": 0, "max_episode_steps": 5}}))
    return folder, config


def test_recard_refuses_a_scheduler_for_a_flow_policy_and_leaves_the_checkpoint(tmp_path):
    folder, config = _checkpoint(tmp_path, "flow_matching")
    with pytest.raises(SystemExit, match="--scheduler applies to diffusion policies"):
        train_main(["recard", str(folder), "--scheduler", "ddpm"])
    assert json.loads((folder / "config.json").read_text()) == config


def test_recard_refuses_zero_inference_steps_and_leaves_the_checkpoint(tmp_path):
    folder, config = _checkpoint(tmp_path, "diffusion")
    with pytest.raises(SystemExit, match="--num-inference-steps must be >= 1"):
        train_main(["recard", str(folder), "--num-inference-steps", "0"])
    assert json.loads((folder / "config.json").read_text()) == config
