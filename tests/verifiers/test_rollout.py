"""RolloutVerifier on real envs: ManiSkill PickCube (state dict) and Pendulum (classic control, shifted)."""
from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

from eve_gym.verifiers.base import VerifierInput, verify
from eve_gym.verifiers.rollout import RolloutVerifier, state_functions


def _input(cands: np.ndarray, n: int, off: int = 0) -> VerifierInput:
    a = cands.shape[-1]
    return VerifierInput("", {}, {}, np.zeros(7), "default", -np.ones(a), np.ones(a), candidates=cands,
                         meta={"env_idx": 0, "n_action_steps": n, "action_offset": off})


def _equal_dicts(a, b) -> list[str]:
    """Keys whose values differ (nested dicts of tensors)."""
    out = []
    for k in a:
        if isinstance(a[k], dict):
            out += [f"{k}.{x}" for x in _equal_dicts(a[k], b[k])]
        elif not torch.equal(torch.as_tensor(a[k]), torch.as_tensor(b[k])):
            out.append(k)
    return out


@pytest.mark.sim
def test_pickcube_state_restored_and_best_chosen():
    from eve_gym.tasks.adapters import make_task_env

    _, env = make_task_env("PickCube-v1@qpos0.1", "pd_ee_delta_pos", max_episode_steps=50)
    try:
        env.reset(seed=3)
        u = env.unwrapped
        for _ in range(3):  # leave the initial state: the arm moves, elapsed steps counts
            env.step(torch.tensor([[0.3, 0.0, -0.5, 1.0]]))
        rng = np.random.default_rng(0)
        cands = rng.uniform(-1, 1, (6, 8, 4)).astype(np.float32)
        cands[2, :, :3] = 0.0  # one candidate that does nothing
        before, steps_before = u.get_state_dict(), u.elapsed_steps.clone()
        v = RolloutVerifier(env)
        assert v.state_kind == "maniskill"
        out = verify(v, _input(cands, n=4))
        after = u.get_state_dict()
        assert _equal_dicts(before, after) == []
        assert torch.equal(u.elapsed_steps, steps_before)
        assert out.verifier == "rollout" and not out.abstained
        # the choice is the argmax of the candidates' rollout rewards, each re-executed here by hand
        save, restore, _ = state_functions(env)
        s0, manual = save(), []
        for c in cands:
            total = 0.0
            for r in range(4):
                _, rew, *_ = env.step(torch.as_tensor(c[r])[None])
                total += float(rew[0])
            manual.append(total)
            restore(s0)
            u.elapsed_steps[:] = steps_before
        assert out.choice == int(np.argmax(manual)), (out.choice, manual, out.reasoning)
        assert np.array_equal(out.trajectory, cands[out.choice])
        assert v.num_env_steps == 6 * 4
    finally:
        env.close()


def _pendulum(shift: str = "mass1.5+anoise0.2"):
    from eve_gym.tasks.gym_tasks import make_gym_task_env

    return make_gym_task_env(f"Pendulum-v1@{shift}")[1]


def test_pendulum_call_leaves_the_episode_unchanged():
    """After a call the shifted Pendulum (noise stream, time limit, physics) steps exactly as if never asked."""
    a, b = _pendulum(), _pendulum()
    for env in (a, b):
        env.reset(seed=7)
        for _ in range(5):
            env.step(torch.tensor([[1.0]]))
    cands = np.linspace(-2, 2, 5, dtype=np.float32)[:, None, None].repeat(4, 1)
    out = verify(RolloutVerifier(a), _input(cands, n=4))
    assert not out.abstained and out.choice_label == f"candidate {out.choice}"
    for _ in range(200):  # to the time limit: the TimeLimit counter must have been restored too
        oa, ra, ta, tra, _ = a.step(torch.tensor([[0.5]]))
        ob, rb, tb, trb, _ = b.step(torch.tensor([[0.5]]))
        assert torch.equal(oa, ob) and torch.equal(ra, rb) and torch.equal(tra, trb)
        if bool(trb[0]):
            break
    assert bool(trb[0])


def test_pendulum_choice_is_the_highest_reward_and_success_mode():
    env = _pendulum("mass1.5")
    env.reset(seed=1)
    cands = np.linspace(-2, 2, 7, dtype=np.float32)[:, None, None].repeat(3, 1)
    v = RolloutVerifier(env)
    scores = v.rollout_scores(cands, n_action_steps=3)
    out = verify(v, _input(cands, n=3))
    assert out.choice == int(np.argmax(scores[:, 1]))
    # replaying each candidate on a fresh env with the same seed gives the same sums
    for i in range(len(cands)):
        fresh = _pendulum("mass1.5")
        fresh.reset(seed=1)
        total = sum(float(fresh.step(torch.as_tensor(cands[i, r])[None])[1][0]) for r in range(3))
        assert total == pytest.approx(scores[i, 1], abs=1e-5)
    sub = verify(RolloutVerifier(env, num_paths=3), _input(cands, n=3))
    assert sub.choice in range(7) and "reward sums" in sub.reasoning


class _Counter(gym.Env):
    """An env with no known state interface: its state is a private counter object."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (1,))
    action_space = gym.spaces.Box(-1, 1, (1,))

    def __init__(self):
        self.box = {"x": 0.0}

    def reset(self, *, seed=None, options=None):
        self.box = {"x": 0.0}
        return np.zeros(1, np.float32), {}

    def step(self, action):
        self.box["x"] += float(np.asarray(action).ravel()[0])
        return np.array([self.box["x"]], np.float32), -abs(self.box["x"] - 0.5), False, False, {}


def test_user_save_restore_pair_and_clear_error():
    from eve_gym.batched import BatchedEnv

    env = BatchedEnv(_Counter())
    with pytest.raises(TypeError, match="pass `save=` and `restore=`"):
        RolloutVerifier(env)
    with pytest.raises(ValueError, match="`save` and `restore`"):
        RolloutVerifier(env, save=lambda: 0)
    env.reset(seed=0)
    base = env.env
    v = RolloutVerifier(env, save=lambda: dict(base.box), restore=lambda s: base.box.update(s))
    cands = np.array([[[1.0]], [[0.5]], [[-1.0]]], np.float32)
    out = verify(v, _input(cands, n=1))
    assert out.choice == 1 and base.box == {"x": 0.0} and v.state_kind == "user"


def test_lookahead_scores_rows_then_the_continuation():
    """With a continuation, each candidate's score is its return over rows + lookahead steps (replayed by hand)."""
    with pytest.raises(ValueError, match="`lookahead`"):
        RolloutVerifier(_pendulum("mass1.5"), lookahead=3)

    def cont(obs):  # a fixed feedback law standing in for the policy's mean action
        return (-2.0 * obs[:, 1:2]).clamp(-2, 2)

    env = _pendulum("mass1.5")
    env.reset(seed=4)
    cands = np.linspace(-2, 2, 4, dtype=np.float32)[:, None, None].repeat(2, 1)
    v = RolloutVerifier(env, continuation=cont, lookahead=5)
    scores = v.rollout_scores(cands, n_action_steps=2)
    for i in range(len(cands)):
        fresh = _pendulum("mass1.5")
        obs, _ = fresh.reset(seed=4)
        total = 0.0
        for r in range(2):
            obs, rew, *_ = fresh.step(torch.as_tensor(cands[i, r])[None])
            total += float(rew[0])
        for _ in range(5):
            obs, rew, *_ = fresh.step(cont(obs))
            total += float(rew[0])
        assert total == pytest.approx(scores[i, 1], abs=1e-5)
    assert v.num_env_steps == 4 * 7
