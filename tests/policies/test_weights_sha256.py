"""Checkpoint integrity: a card records its weights' SHA-256; loading refuses weights changed after it."""

from __future__ import annotations

import json
import logging
import shutil

import pytest

from eve_gym.policies.cards import card_path, verify_weights, weights_sha256
from eve_gym.policies.factory import CHECKPOINT_DIR, available_checkpoints, load_policy
from eve_gym.policies.modeling import CheckpointError

SHIPPED = available_checkpoints()  # every shipped folder, the SB3 agent (no card.json, its config.json) too
NAME = "PickCube-v1-diffusion"


def test_every_shipped_checkpoint_has_a_card():
    assert len(SHIPPED) >= 10 and "Pendulum-v1-sac" in SHIPPED
    assert {n: card_path(CHECKPOINT_DIR / n) is not None for n in SHIPPED} == dict.fromkeys(SHIPPED, True)
    assert card_path(CHECKPOINT_DIR / "Pendulum-v1-sac").name == "config.json"


@pytest.mark.parametrize("name", SHIPPED)
def test_every_shipped_card_records_the_sha256_of_its_weights(name):
    card = json.loads(card_path(CHECKPOINT_DIR / name).read_text())
    assert card.get("weights_sha256") == weights_sha256(CHECKPOINT_DIR / name) != {}
    verify_weights(CHECKPOINT_DIR / name)


@pytest.mark.parametrize("name", SHIPPED)
def test_every_shipped_checkpoint_with_changed_weights_is_refused_by_load_policy(name, tmp_path):
    ck = _tampered(tmp_path, name)
    with pytest.raises(CheckpointError, match="does not match its (card|config).json") as exc:
        load_policy(str(ck))
    assert str(ck / "model.safetensors") in str(exc.value) and "\n" not in str(exc.value)


def test_a_saved_sb3_agent_records_the_sha256_of_its_weights(tmp_path):
    from eve_gym.policies.sb3 import load_sb3_checkpoint, save_sb3_checkpoint

    save_sb3_checkpoint(load_sb3_checkpoint(CHECKPOINT_DIR / "Pendulum-v1-sac"), tmp_path / "sb3", env_id="Pendulum-v1")
    config = json.loads((tmp_path / "sb3" / "config.json").read_text())
    assert config["weights_sha256"] == weights_sha256(tmp_path / "sb3") != {}
    load_policy(str(tmp_path / "sb3"))
    with pytest.raises(CheckpointError, match="model.safetensors does not match its config.json"):
        load_policy(str(_tampered(tmp_path, str(tmp_path / "sb3"), "changed")))


def _tampered(tmp_path, name=NAME, dest="ck"):
    ck = tmp_path / dest
    shutil.copytree(CHECKPOINT_DIR / name, ck)
    data = bytearray((ck / "model.safetensors").read_bytes())
    data[-1] ^= 0x01  # one bit of the last weight: the file still loads, its values changed
    (ck / "model.safetensors").write_bytes(bytes(data))
    return ck


def test_changed_weights_are_refused_in_one_line_naming_the_file(tmp_path):
    ck = _tampered(tmp_path)
    with pytest.raises(CheckpointError) as exc:
        load_policy(str(ck))
    msg = str(exc.value)
    assert "\n" not in msg and str(ck / "model.safetensors") in msg and "does not match its card.json" in msg
    assert "--accept-modified-weights" in msg


def test_changed_weights_load_when_accepted_with_a_warning(tmp_path, caplog):
    ck = _tampered(tmp_path)
    with caplog.at_level(logging.WARNING):
        policy = load_policy(str(ck), accept_modified_weights=True)
    assert policy.metadata.env_id == "PickCube-v1"
    assert "accepted modified weights" in caplog.text


def test_an_old_card_without_the_field_loads_with_a_warning(tmp_path, caplog):
    ck = tmp_path / "old"
    shutil.copytree(CHECKPOINT_DIR / NAME, ck)
    card = json.loads((ck / "card.json").read_text())
    del card["weights_sha256"]
    (ck / "card.json").write_text(json.dumps(card))
    with caplog.at_level(logging.WARNING):
        load_policy(str(ck))
    assert "records no weights_sha256" in caplog.text


def test_eve_eval_refuses_changed_weights_before_any_env_unless_accepted(tmp_path, capsys, monkeypatch):
    from eve_gym.cli import eval as cli
    from eve_gym.eval import preflight
    from eve_gym.tasks import adapters

    ck = _tampered(tmp_path)
    monkeypatch.setattr(adapters, "make_task_env", lambda *a, **k: pytest.fail("an env was built"))
    args = ["--tasks", "PickCube-v1", "--arms", "base", "--policy", str(ck), "--out", str(tmp_path / "o")]
    with pytest.raises(SystemExit) as exc:
        cli.main(args)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--policy" in err[0] and "does not match its card.json" in err[0]
    cfg = cli.resolve(
        cli.EvalArgs(
            tasks=("PickCube-v1",),
            arms=("base",),
            policy=str(ck),
            out=str(tmp_path / "o"),
            accept_modified_weights=True,
        )
    )
    preflight.preflight(cfg, check_network=False)  # accepted: the checks pass
