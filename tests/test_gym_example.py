"""The worked example outside ManiSkill: the shipped SB3 SAC agent on Pendulum-v1, steered by the rollout verifier."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from eve_gym.eval.config import EvalConfig
from eve_gym.eval.presets import ARMS
from eve_gym.policies.factory import CHECKPOINT_DIR, load_policy
from eve_gym.policies.sb3 import SB3ChunkPolicy, load_sb3_checkpoint, save_sb3_checkpoint


def test_shipped_agent_is_safetensors_and_json_and_round_trips(tmp_path):
    folder = CHECKPOINT_DIR / "Pendulum-v1-sac"
    assert sorted(p.name for p in folder.iterdir()) == ["README.md", "config.json", "model.safetensors"]  # no pickle
    policy = load_policy("Pendulum-v1-sac")
    assert isinstance(policy, SB3ChunkPolicy) and policy.metadata.env_id == "Pendulum-v1"
    assert (policy.metadata.chunk_size, policy.metadata.n_action_steps) == (4, 2)
    save_sb3_checkpoint(policy.model, tmp_path / "again", env_id="Pendulum-v1")
    again = load_sb3_checkpoint(tmp_path / "again")
    a, b = policy.model.policy.state_dict(), again.policy.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    obs = torch.tensor([[[1.0, 0.0, 0.0]], [[-1.0, 0.0, 1.0]]])
    noise = torch.zeros(2, 3, 4, 1)
    up = policy.sample(obs, 3, noise=noise)
    assert up.shape == (2, 3, 4, 1) and torch.equal(up[:, 0], up[:, 1])
    # a trained swing-up agent: hanging still it pushes (|u| large); upright and still it barely acts
    assert float(up[1, 0, 0].abs()) > 1.0 and float(up[0, 0, 0].abs()) < 0.5


def test_bad_sb3_config_is_one_clear_error(tmp_path):
    folder = tmp_path / "bad"
    folder.mkdir()
    (folder / "config.json").write_text(json.dumps({"type": "sb3", "algorithm": "TD3"}))
    with pytest.raises(ValueError, match="`algorithm` must be one of"):
        load_sb3_checkpoint(folder)


def test_shift_and_success_are_seeded_by_the_episode():
    from eve_gym.tasks.gym_tasks import make_gym_task_env, parse_gym_shift

    assert parse_gym_shift("mass3+anoise0.1+delay2") == {"mass": 3.0, "anoise": 0.1, "delay": 2}
    with pytest.raises(ValueError, match="unknown gym-task shift 'fric2'"):
        parse_gym_shift("fric2")
    _, env = make_gym_task_env("Pendulum-v1@mass3", max_episode_steps=30)
    masses = []
    for seed in (5, 6, 5):
        _, info = env.reset(seed=seed)
        masses.append(float(env.env.unwrapped.m))
        assert not bool(info["success"][0])
    assert masses[0] == masses[2] != masses[1] and all(2.7 <= m <= 3.3 for m in masses)
    env.env.unwrapped.state = np.array([0.0, 0.0])  # balanced from now on: success only on the last step
    flags = [bool(env.step(torch.zeros(1, 1))[4]["success"][0]) for _ in range(30)]
    assert flags == [False] * 29 + [True]


@pytest.mark.slow
def test_eve_eval_runs_the_worked_example(tmp_path):
    """eve-eval on Pendulum-v1@mass3, base vs the rollout verifier: the same records as ManiSkill tasks."""
    from eve_gym.eval.evaluate import run_eval
    from eve_gym.runs import RunDirectory

    cfg = EvalConfig(tasks=("Pendulum-v1@mass3",), arms=(ARMS["base"], ARMS["rollout_select"], ARMS["rollout_average"]),
                     episodes=1, num_candidates=4, max_episode_steps=12, workers=1, out=str(tmp_path / "run"))
    run_eval(cfg, argv=["test"], progress=False)
    recs = {r["arm"]: r for r in RunDirectory(tmp_path / "run").read_records()}
    assert set(recs) == {"base", "rollout_select", "rollout_average"}
    assert all(r.get("error") in (None, "") for r in recs.values()), [r.get("error") for r in recs.values()]
    assert recs["base"]["verifier_calls"] == 0 and recs["base"]["length"] == 12
    for arm in ("rollout_select", "rollout_average"):
        r = recs[arm]
        assert (r["verifier_calls"], r["interventions"], r["fallbacks"]) == (7, 6, 0), r  # asked at reset + 6 replans
        assert all("rollout" in e["choice"] for e in r["extra"]["interventions"])
    assert (tmp_path / "run" / "summary.json").is_file()
