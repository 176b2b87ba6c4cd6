"""Tests for eve_gym.vector: B ManiSkill CPU envs as one batched env (per-env seeds, partial reset, held rows)."""

from __future__ import annotations

import pytest
import torch

from eve_gym.envs import make_env
from eve_gym.sim import check_backend
from eve_gym.vector import CPUVectorEnv, row_seeds
from eve_gym.wrappers._util import per_row, row_env, row_info, runs_whole_chunk

KW = {"control_mode": "pd_ee_delta_pos", "max_episode_steps": 6, "render_mode": None}


def test_row_seeds_one_per_row_or_consecutive():
    assert row_seeds(5, 3) == [5, 6, 7]
    assert row_seeds([9, 2], 2) == [9, 2]
    assert row_seeds(torch.tensor([4]), 1) == [4]
    assert row_seeds(None, 2) == [None, None]
    with pytest.raises(ValueError, match="2 entries for 3 reset rows"):
        row_seeds([1, 2], 3)
    with pytest.raises(TypeError, match="int or a sequence of ints"):
        row_seeds(1.5, 1)


def test_check_backend_refuses_what_this_machine_cannot_run():
    check_backend("cpu", "cpu", 4)
    check_backend("cpu", "auto", 1)
    with pytest.raises(ValueError, match="--num-envs must be an int >= 1"):
        check_backend("cpu", "cpu", 0)
    with pytest.raises(ValueError, match="--device must be one of"):
        check_backend("cpu", "tpu", 1)
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="--sim-backend gpu needs a CUDA device"):
            check_backend("gpu", "cpu", 4)
        with pytest.raises(ValueError, match="--device cuda needs a CUDA device"):
            check_backend("cpu", "cuda", 1)
        with pytest.raises(ValueError, match="--sim-backend gpu needs a CUDA device"):
            make_env("PickCube-v1", sim_backend="gpu", num_envs=4, **KW)  # refused before anything is built


@pytest.mark.sim
def test_rows_are_the_envs_they_are_alone():
    """Row b of B envs reset with seed s_b is the single env reset with s_b; a partial reset changes only its row
    (with the next episode's seed), and an env's steps do not depend on the other rows."""
    env = make_env("PickCube-v1", num_envs=3, **KW)
    alone = make_env("PickCube-v1", **KW)
    try:
        assert isinstance(env, CPUVectorEnv) and env.num_envs == 3 and runs_whole_chunk(env)
        obs, info = env.reset(seed=[11, 12, 13])
        assert obs.shape[0] == 3 and info["success"].shape == (3,)
        for b, s in enumerate([11, 12, 13]):
            o, _ = alone.reset(seed=s)
            torch.testing.assert_close(obs[b : b + 1], o, rtol=0, atol=0)
        assert not torch.equal(obs[0], obs[1])
        act = torch.zeros(3, 4)
        act[:, 0] = 0.5
        obs1, *_ = env.step(act)
        obs2, _ = env.reset(seed=[20], options={"env_idx": torch.tensor([1])})
        torch.testing.assert_close(obs2[[0, 2]], obs1[[0, 2]], rtol=0, atol=0)  # the others go on
        o, _ = alone.reset(seed=20)
        torch.testing.assert_close(obs2[1:2], o, rtol=0, atol=0)
        # per-row access for task code written for one env
        u, j = row_env(env, 2)
        assert j == 0 and u is env.envs[2].unwrapped
        tcp = per_row(lambda e: e.agent.tcp.pose.p[:, 0], env)
        assert tcp.shape == (3,)
        assert row_info({"x": torch.arange(3), "y": [1, 2, 3], "z": 5}, 1) == {"x": torch.tensor([1]), "y": [2], "z": 5}
    finally:
        env.close()
        alone.close()


@pytest.mark.sim
def test_a_finished_row_is_held_until_its_reset():
    env = make_env("PickCube-v1", num_envs=2, **{**KW, "max_episode_steps": 2})
    try:
        env.reset(seed=[1, 2])
        env.step(torch.zeros(2, 4))
        env.reset(seed=[3], options={"env_idx": [1]})  # row 1 is now one step behind row 0
        obs, r, term, trunc, info = env.step(torch.zeros(2, 4))
        assert trunc.tolist() == [True, False] and env.done.tolist() == [True, False]
        held = obs[0].clone()
        obs, r, term, trunc, info = env.step(torch.ones(2, 4))
        assert trunc.tolist() == [True, True]
        assert r[0] == 0.0 and torch.equal(obs[0], held)  # row 0 was not stepped
        env.reset(seed=[4], options={"env_idx": [0]})
        assert env.done.tolist() == [False, True]
    finally:
        env.close()
