"""Fetch joint-space decoding and primitives (eve_gym.robots.fetch_decoder), pinned on a real FetchPick-v1 env."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

import eve_gym.tasks.adapters  # noqa: F401  (registers eve_gym's envs, the Fetch subtasks among them)
from eve_gym.robots.fetch_decoder import (
    BASE_FORWARD_ROW,
    BASE_YAW_ROW,
    CALIBRATED,
    COMMANDED,
    GRIPPER_ROW,
    MOBILE_PRIMITIVES,
    TORSO_ROW,
    FetchGains,
    FetchPathDecoder,
    FetchPrimitiveMapper,
    integrate_chain,
)
from eve_gym.robots.fetch_kinematics import ARM_SLICE, CHAIN_JOINTS, MANISKILL_QPOS_ORDER, FetchKinematics, chain_qpos
from eve_gym.tasks.fetch_home import ARM_QPOS_IDX, REST_QPOS

CHAIN_IDX = [MANISKILL_QPOS_ORDER.index(n) for n in CHAIN_JOINTS]


@pytest.fixture(scope="module")
def kin() -> FetchKinematics:
    return FetchKinematics()


@pytest.fixture(scope="module")
def env():
    e = gym.make("FetchPick-v1", obs_mode="state", control_mode="pd_joint_delta_pos", sim_backend="cpu",
                 render_backend="cpu")
    yield e
    e.close()


def _hold(q: np.ndarray) -> np.ndarray:
    """Holds head and torso (the delta controller lets the torso sag on a zero command)."""
    a = np.zeros(13, np.float32)
    a[8:11] = np.clip((REST_QPOS[[4, 6, 3]] - q[[4, 6, 3]]) / 0.1, -1, 1)
    a[GRIPPER_ROW] = 1.0
    return a


def _qpos(env) -> np.ndarray:
    return env.unwrapped.agent.robot.get_qpos()[0].numpy().astype(np.float64)


def _tcp(env) -> np.ndarray:
    return env.unwrapped.agent.tcp.pose.p[0].numpy().astype(np.float64)


def _root(env) -> np.ndarray:
    return env.unwrapped.agent.robot.pose.raw_pose[0].numpy().astype(np.float64)


def _chunk(rng: np.random.Generator, h: int = 8) -> np.ndarray:
    a = np.zeros((h, 13), np.float32)
    a[:, :7] = rng.uniform(-0.6, 0.6, (h, 7))
    a[:, GRIPPER_ROW] = 1.0
    a[:, TORSO_ROW] = -0.5
    a[:, BASE_FORWARD_ROW] = 0.4
    a[:, BASE_YAW_ROW] = 0.3
    return a


def test_gains_are_validated() -> None:
    with pytest.raises(ValueError, match="`arm` gain"):
        FetchGains(arm=0.0)
    with pytest.raises(ValueError, match="`forward_lag`"):
        FetchGains(forward_lag=1.0)
    with pytest.raises(ValueError, match="13 dims"):
        FetchPathDecoder()(np.zeros((1, 4, 8)), np.zeros(7), REST_QPOS, np.r_[0, 0, 0, 1, 0, 0, 0])


@pytest.mark.sim
def test_commanded_path_is_the_simulators_tcp_at_the_commanded_configurations(env, kin) -> None:
    """The decoded path of the commanded targets (every step reaching its target) equals the
    simulator's own TCP after putting the robot at each modelled configuration (arm, torso and base
    rows all moving), to 1e-5 m."""
    env.reset(seed=0)
    q0, root = _qpos(env), _root(env)
    chunk = _chunk(np.random.default_rng(0))
    path = FetchPathDecoder(COMMANDED, kin)(chunk[None], np.zeros(7), q0, root)[0]
    qs = integrate_chain(chain_qpos(q0), chunk, kin, COMMANDED)
    robot = env.unwrapped.agent.robot
    sim = []
    for q11 in qs:
        q15 = q0.copy()
        q15[CHAIN_IDX] = q11
        robot.set_qpos(torch.as_tensor(q15, dtype=torch.float32)[None])
        sim.append(_tcp(env))
    sim = np.stack(sim)
    assert np.linalg.norm(sim[-1] - sim[0]) > 0.1  # the chunk moves the TCP
    np.testing.assert_allclose(path, sim, atol=1e-5)


@pytest.mark.sim
def test_decoder_rows_are_the_controllers_rows(env, kin) -> None:
    """Stepping the env, the arm and torso targets the controller sets are the decoder's commanded
    one-step configuration from the measured qpos; the base moves along its heading and turns with
    the sign of its rows."""
    env.reset(seed=1)
    ctrl = env.unwrapped.agent.controller.controllers
    chunk = _chunk(np.random.default_rng(1))
    q_start = _qpos(env)
    low, high = env.unwrapped.agent.robot.get_qlimits()[0].numpy().T  # the joints stop at their limits
    for row in chunk:
        q = _qpos(env)
        env.step(torch.as_tensor(row)[None])
        want = integrate_chain(chain_qpos(q), row[None], kin, COMMANDED)[1]
        arm = np.clip(ctrl["arm"]._target_qpos[0].numpy(), low[ARM_QPOS_IDX], high[ARM_QPOS_IDX])
        np.testing.assert_allclose(arm, want[ARM_SLICE], atol=1e-5)
        np.testing.assert_allclose(float(ctrl["body"]._target_qpos[0, 2]), want[3], atol=1e-5)
    q_end = _qpos(env)
    heading = np.array([np.cos(q_start[2]), np.sin(q_start[2])])
    assert (q_end[:2] - q_start[:2]) @ heading > 0.05  # row 11 > 0: forward
    assert q_end[2] - q_start[2] > 0.2  # row 12 > 0: counter-clockwise
    assert q_end[3] < q_start[3] - 0.005  # row 10 < 0: torso down


def expert_chunks(env, seed: int, steps: int = 96, h: int = 8):
    """(start qpos, root, chunk (h, 13), executed TCPs (h+1, 3)) of the scripted expert's rollout."""
    from eve_gym.tasks.fetch_expert import FetchExpert

    env.reset(seed=seed)
    expert = FetchExpert(env)
    out, rows, tcps, q0 = [], [], [_tcp(env)], _qpos(env)
    for _ in range(steps):
        a = expert.act()
        env.step(a)
        rows.append(a[0].numpy())
        tcps.append(_tcp(env))
        if len(rows) == h:
            out.append((q0, _root(env), np.stack(rows), np.stack(tcps)))
            rows, tcps, q0 = [], [_tcp(env)], _qpos(env)
    return out


@pytest.mark.sim
def test_executed_tcp_follows_the_calibrated_decoding(env, kin) -> None:
    """The scripted expert's 8-step chunks (base approach, reach, descend, grasp, lift), decoded
    from each chunk's start qpos: the calibrated model predicts the executed TCP path far better
    than the commanded targets do (the arm's PD realises ~0.37 of each delta), measured here."""
    cal, cmd = FetchPathDecoder(CALIBRATED, kin), FetchPathDecoder(COMMANDED, kin)
    err_cal, err_cmd, moved = [], [], []
    for q0, root, chunk, tcps in expert_chunks(env, seed=0):
        err_cal.append(np.linalg.norm(cal(chunk[None], None, q0, root)[0] - tcps, axis=-1).max())
        err_cmd.append(np.linalg.norm(cmd(chunk[None], None, q0, root)[0] - tcps, axis=-1).max())
        moved.append(np.linalg.norm(tcps[-1] - tcps[0]))
    err_cal, err_cmd = np.array(err_cal), np.array(err_cmd)
    print(f"executed vs decoded, max over each 8-step chunk (m): calibrated median {np.median(err_cal):.4f} "
          f"max {err_cal.max():.4f}; commanded median {np.median(err_cmd):.4f} max {err_cmd.max():.4f}; "
          f"TCP moved median {np.median(moved):.3f} over {len(moved)} chunks")
    assert np.median(err_cal) < 0.5 * np.median(err_cmd)
    assert np.median(err_cal) < 0.02 and err_cal.max() < 0.06


@pytest.mark.sim
def test_mobile_primitives_move_their_rows_only(env, kin) -> None:
    """Each mobile primitive sets only its row (on the executed rows) and, stepped in the env, moves
    the base forward / back, turns it left / right or raises / lowers the torso, leaving the rest."""
    robot = env.unwrapped.agent.robot
    expected = {"Base Forward": (BASE_FORWARD_ROW, 1), "Base Back": (BASE_FORWARD_ROW, -1),
                "Turn Left": (BASE_YAW_ROW, 1), "Turn Right": (BASE_YAW_ROW, -1),
                "Torso Up": (TORSO_ROW, 1), "Torso Down": (TORSO_ROW, -1)}
    assert set(MOBILE_PRIMITIVES) == set(expected)
    for name, (row, sign) in expected.items():
        env.reset(seed=2)
        q = _qpos(env)
        q[3] = 0.25  # the torso below its top (the rest keyframe sits at the upper limit)
        robot.set_qpos(torch.as_tensor(q, dtype=torch.float32)[None])
        env.unwrapped.agent.controller.reset()
        q0, tcp0 = _qpos(env), _tcp(env)
        mapper = FetchPrimitiveMapper(q0, _root(env), action_offset=1, n_action_steps=8, kinematics=kin)
        traj, mask = mapper.mobile(name, 16)
        assert traj.shape == mask.shape == (16, 13)
        want = np.zeros((16, 13), bool)
        want[1:9, row] = True
        np.testing.assert_array_equal(mask, want)
        assert np.all(np.sign(traj[1:9, row]) == sign) and np.all(traj[~mask] == 0)
        for r in traj[1:9]:
            a = r.copy()
            a[GRIPPER_ROW] = 1.0
            if row != TORSO_ROW:
                a[TORSO_ROW] = np.clip((q0[3] - _qpos(env)[3]) / 0.1, -1, 1)  # hold the torso as a policy would
            env.step(torch.as_tensor(a)[None])
        q1 = _qpos(env)
        forward = (q1[:2] - q0[:2]) @ [np.cos(q0[2]), np.sin(q0[2])]
        moved = {BASE_FORWARD_ROW: forward, BASE_YAW_ROW: q1[2] - q0[2], TORSO_ROW: q1[3] - q0[3]}
        assert sign * moved[row] > {BASE_FORWARD_ROW: 0.02, BASE_YAW_ROW: 0.05, TORSO_ROW: 0.003}[row], (name, moved)
        still = {BASE_FORWARD_ROW: 0.005, BASE_YAW_ROW: 0.01, TORSO_ROW: 0.003}
        for other, value in moved.items():
            if other != row:
                assert abs(value) < still[other], (name, moved)
        assert np.abs(q1[ARM_QPOS_IDX] - q0[ARM_QPOS_IDX]).max() < 0.03, name
        predicted = mapper.mobile_displacements(16)[name]
        executed = _tcp(env) - tcp0
        print(f"{name}: TCP moved {np.round(executed, 3).tolist()}, predicted {np.round(predicted, 3).tolist()}")
        assert np.linalg.norm(executed - predicted) < 0.02, (name, executed, predicted)


@pytest.mark.sim
def test_arm_nudge_moves_the_tcp_through_the_jacobian(env, kin) -> None:
    """A 5 cm world nudge becomes arm-row deltas (DLS on Fetch's Jacobian) that move the TCP that way."""
    for disp in ([0.05, 0, 0], [0, 0.05, 0], [0, 0, -0.05]):
        env.reset(seed=3)
        for _ in range(3):
            env.step(torch.as_tensor(_hold(_qpos(env)))[None])
        q0, tcp0 = _qpos(env), _tcp(env)
        mapper = FetchPrimitiveMapper(q0, _root(env), action_offset=1, n_action_steps=8, kinematics=kin)
        traj, mask = mapper(np.array(disp), None, 16)
        want = np.zeros((16, 13), bool)
        want[1:9, :7] = True
        np.testing.assert_array_equal(mask, want)
        assert mapper(np.array(disp), -1.0, 16)[1][1:9, GRIPPER_ROW].all()
        for r in traj[1:9]:
            a = _hold(_qpos(env))
            a[:7] = r[:7]
            env.step(torch.as_tensor(a)[None])
        for _ in range(3):  # let the PD settle on the last target
            a = _hold(_qpos(env))
            env.step(torch.as_tensor(a)[None])
        moved = _tcp(env) - tcp0
        d = np.array(disp)
        cos = moved @ d / (np.linalg.norm(moved) * np.linalg.norm(d))
        print(f"nudge {disp}: TCP moved {np.round(moved, 4).tolist()} (cos {cos:.3f})")
        assert cos > 0.9 and 0.5 * 0.05 < moved @ d / 0.05 < 1.5 * 0.05, (disp, moved)
