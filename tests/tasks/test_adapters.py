"""Task adapters: task names with shifts, privileged state and oracle targets on real envs."""
from __future__ import annotations

import pytest

from eve_gym.tasks import TASKS, get_task
from eve_gym.tasks.shifts import parse_shift


def test_get_task_parses_shift_suffixes():
    task, shift = get_task("PushCube-v1@qpos0.1+anoise0.2+delay2")
    assert task.env_id == "PushCube-v1" and task.horizon == 100
    assert shift == {"robot_init_qpos_noise": 0.1, "action_noise": 0.2, "action_delay": 2}


@pytest.mark.parametrize("bad", ["Nope-v1", "PickCube-v1@tilt3"])
def test_get_task_rejects_unknown_tasks_and_shifts(bad):
    with pytest.raises((KeyError, ValueError)):
        get_task(bad)


def test_every_offline_task_has_an_instruction_and_explicit_horizon():
    for name in ("PickCube-v1", "StackCube-v1", "PushCube-v1", "PullCube-v1", "PlaceSphere-v1", "OpenDrawer-v1",
                 "CloseDrawer-v1"):
        t = TASKS[name]
        assert t.instruction and t.horizon > 50 and t.subtask in ("pick", "place", "open", "close")
    assert parse_shift("") == {}


@pytest.mark.sim
def test_place_sphere_adapter_tracks_the_ball_into_the_bin_on_a_real_env():
    """PlaceSphere-v1 (SimplerEnv-style place): the oracle aims above the bin, and the tracker's
    obj_at_goal and the env's success follow the ball when it rests in the bin."""
    import torch
    from mani_skill.utils.structs.pose import Pose

    from eve_gym.ops.failure_modes import label_episode
    from eve_gym.tasks import make_task_env

    task, env = make_task_env("PlaceSphere-v1", "pd_ee_delta_pos")
    try:
        _, info = env.reset(seed=0)
        u = env.unwrapped
        s = task.state(u, 0)
        assert s["half_size"] == pytest.approx(0.02) and s["goal"] is not None
        target, grip, phase = task.oracle(s)
        assert phase == "pre-grasp" and grip == 1.0 and target[2] > s["obj"][2]  # above the ball, gripper open
        signals = task.signals()
        rows = [signals.step(u, info)]
        raw = u.bin.pose.raw_pose.clone()
        raw[:, 2] += 0.02 + float(u.block_half_size[0])  # put the ball where PlaceSphere counts success
        u.obj.set_pose(Pose.create(raw))
        success = []
        for _ in range(15):
            _, _, _, _, info = env.step(torch.zeros(1, 4))
            rows.append(signals.step(u, info))
            success.append(bool(info["success"][0]))
        assert not bool(rows[0]["obj_at_goal"][0]) and bool(rows[-1]["obj_at_goal"][0]) and success[-1]
        infos = {k: torch.stack([r[k][0] for r in rows[1:]]).numpy() for k in rows[0]}
        label, events = label_episode("place", torch.tensor(success).numpy(), infos)
        assert label.endswith("_success") and "success" in events
    finally:
        env.close()
