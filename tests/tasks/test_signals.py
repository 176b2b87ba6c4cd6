"""Tests for eve_gym.tasks.signals: batched logic on a fake env, then real PickCube-v1 runs."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from eve_gym.ops.failure_modes import label_episode
from eve_gym.tasks.signals import ARTICULATION_KEYS, EventSignals

B = 3
LINKS = ["link0", "hand", "leftfinger", "rightfinger"]


# --------------------------------------------------------------------------------------------- #
# A batched fake of the few ManiSkill calls EventSignals makes (B = 3 envs)
# --------------------------------------------------------------------------------------------- #
class _Named(SimpleNamespace):
    def __hash__(self) -> int:
        return id(self)


class FakeEnv:
    """Net forces per link (B, L, 3), pairwise finger-target forces, a cube and a goal site."""

    def __init__(self) -> None:
        self.device = torch.device("cpu")
        self.unwrapped = self
        self.net = torch.zeros(B, len(LINKS), 3)
        self.pair = {"leftfinger": torch.zeros(B, 3), "rightfinger": torch.zeros(B, 3)}
        self.grasping = torch.zeros(B, dtype=torch.bool)
        self.cube = _Named(name="cube", pose=SimpleNamespace(p=torch.zeros(B, 3)))
        self.goal_site = _Named(name="goal", pose=SimpleNamespace(p=torch.zeros(B, 3)))
        self.angles: list[float] = []
        links = {name: _Named(name=name) for name in LINKS}
        robot = SimpleNamespace(links_map=links, get_net_contact_forces=self._net_forces)
        self.agent = SimpleNamespace(
            robot=robot,
            finger1_link=links["leftfinger"],
            finger2_link=links["rightfinger"],
            is_grasping=self._is_grasping,
        )
        self.scene = SimpleNamespace(get_pairwise_contact_forces=self._pair, actors={"box": self.goal_site})

    def _net_forces(self, names: list[str]) -> torch.Tensor:
        return self.net[:, [LINKS.index(n) for n in names]]

    def _pair(self, finger, target) -> torch.Tensor:
        assert target is self.cube
        return self.pair[finger.name]

    def _is_grasping(self, target, max_angle: float = 85) -> torch.Tensor:
        self.angles.append(max_angle)
        return self.grasping.clone()


def test_robot_force_sums_link_norms_without_fingers():
    env = FakeEnv()
    env.net[:, 0] = torch.tensor([3.0, 4.0, 0.0])  # |F| = 5 on link0 in every env
    env.net[1, 1] = torch.tensor([0.0, 0.0, 2.0])  # the hand, env 1 only
    env.net[:, 2:] = 100.0  # fingers: ignored
    out = EventSignals("cube").step(env)
    torch.testing.assert_close(out["robot_force"], torch.tensor([5.0, 7.0, 5.0]))


def test_cumulative_force_accumulates_and_partial_reset_zeroes_only_those_rows():
    env = FakeEnv()
    env.net[:, 0, 0] = torch.tensor([1.0, 2.0, 3.0])
    signals = EventSignals("cube")
    for _ in range(3):
        out = signals.step(env)
    torch.testing.assert_close(out["robot_cumulative_force"], torch.tensor([3.0, 6.0, 9.0]))
    signals.reset(torch.tensor([1]))
    out = signals.step(env)
    torch.testing.assert_close(out["robot_cumulative_force"], torch.tensor([4.0, 2.0, 12.0]))
    signals.reset()
    torch.testing.assert_close(signals.step(env)["robot_cumulative_force"], torch.tensor([1.0, 2.0, 3.0]))


def test_cumulative_force_returned_is_a_copy():
    env = FakeEnv()
    env.net[:, 0, 0] = 1.0
    signals = EventSignals("cube")
    first = signals.step(env)["robot_cumulative_force"]
    signals.step(env)
    torch.testing.assert_close(first, torch.ones(B))


def test_pairwise_force_is_the_sum_of_both_finger_norms_and_grasp_uses_30_degrees():
    env = FakeEnv()
    env.pair["leftfinger"][0] = torch.tensor([0.0, 3.0, 4.0])
    env.pair["rightfinger"][0] = torch.tensor([0.0, -1.0, 0.0])
    env.pair["rightfinger"][2] = torch.tensor([2.0, 0.0, 0.0])
    env.grasping[0] = True
    out = EventSignals("cube").step(env)
    torch.testing.assert_close(out["robot_target_pairwise_force"], torch.tensor([6.0, 0.0, 2.0]))
    assert out["is_grasped"].tolist() == [True, False, False]
    assert env.angles == [30]


@pytest.mark.parametrize(
    ("goal", "radius", "expected"),
    [
        (lambda env: env.goal_site.pose.p, 0.15, [True, True, False]),  # MS-HAB's default radius
        ("goal_site", 0.05, [True, False, False]),
        ("goal_site", lambda env: torch.tensor([0.01, 0.2, 0.2]), [False, True, False]),
    ],
)
def test_obj_at_goal_uses_the_radius(goal, radius, expected):
    env = FakeEnv()
    env.cube.pose.p[:, 0] = torch.tensor([0.05, 0.1, 0.3])
    out = EventSignals("cube", goal=goal, goal_radius=radius).step(env)
    assert out["obj_at_goal"].tolist() == expected


def test_no_goal_no_obj_at_goal_and_every_signal_is_batched():
    out = EventSignals("cube").step(FakeEnv())
    assert set(out) == {"robot_force", "robot_cumulative_force", "robot_target_pairwise_force", "is_grasped"}
    assert all(v.shape == (B,) for v in out.values())


def test_target_may_be_a_callable_or_a_scene_actor_name():
    env = FakeEnv()
    env.pair["leftfinger"][:, 0] = 1.0
    got = EventSignals(lambda e: e.cube).step(env)["robot_target_pairwise_force"]
    torch.testing.assert_close(got, torch.ones(B))
    with pytest.raises(AssertionError):  # "box" resolves to the goal site, which the fake rejects
        EventSignals("box").step(env)
    with pytest.raises(ValueError, match="neither"):
        EventSignals("nothing").step(env)


def test_articulation_keys_are_copied_from_info():
    info = {key: torch.arange(B, dtype=torch.float32) for key in ARTICULATION_KEYS}
    info["articulation_open"] = torch.tensor([True, False, True])
    out = EventSignals("cube", articulation=True).step(FakeEnv(), info)
    assert out["articulation_open"].tolist() == [True, False, True]
    torch.testing.assert_close(out["handle_active_joint_qpos"], torch.arange(B, dtype=torch.float32))
    with pytest.raises(ValueError, match="handle_active_joint_qmax"):
        EventSignals("cube", articulation=True).step(
            FakeEnv(), {k: v for k, v in info.items() if "qmax" not in k}
        )
    with pytest.raises(ValueError, match="info"):
        EventSignals("cube", articulation=True).step(FakeEnv())


@pytest.mark.parametrize(
    ("kwargs", "error"),
    [
        ({"target": 3}, TypeError),
        ({"target": "cube", "goal": 1.0}, TypeError),
        ({"target": "cube", "goal_radius": 0.0}, ValueError),
    ],
)
def test_bad_arguments_are_rejected(kwargs, error):
    with pytest.raises(error):
        EventSignals(**kwargs)


# --------------------------------------------------------------------------------------------- #
# Real ManiSkill3 envs (CPU backend, one env)
# --------------------------------------------------------------------------------------------- #
@pytest.fixture(scope="module")
def pick_env():
    import gymnasium as gym
    import mani_skill.envs  # noqa: F401  (registers the envs; a core dependency: never skipped)
    env = gym.make(
        "PickCube-v1",
        obs_mode="state",
        control_mode="pd_ee_delta_pos",
        sim_backend="cpu",
        render_backend="cpu",
    )
    yield env
    env.close()


def _towards(env, point: torch.Tensor, gripper: float) -> torch.Tensor:
    """pd_ee_delta_pos action (one unit = 0.1 m) moving the TCP towards ``point``."""
    delta = (point - env.unwrapped.agent.tcp.pose.p) / 0.1
    return torch.cat([delta.clamp(-1, 1), torch.full((1, 1), gripper)], dim=1)


def _run(env, signals: EventSignals, plan, steps: int, probe=None) -> dict[str, np.ndarray]:
    """Steps ``env`` with ``plan(step) -> action``; returns each signal stacked over the steps.

    ``probe(env) -> float``, if given, is recorded after every step under ``"probe"``.
    """
    trace: dict[str, list[float]] = {}
    for i in range(steps):
        _, _, _, _, info = env.step(plan(i))
        for key, value in signals.step(env, info).items():
            trace.setdefault(key, []).append(float(value[0]))
        if probe is not None:
            trace.setdefault("probe", []).append(probe(env))
    return {key: np.asarray(values) for key, values in trace.items()}


@pytest.mark.sim
def test_pick_cube_grasp_then_release_shows_is_grasped_rise_and_fall(pick_env):
    pick_env.reset(seed=0)
    env = pick_env.unwrapped
    signals = EventSignals("cube", goal=lambda e: e.goal_site.pose.p, goal_radius=0.025)
    lift = torch.tensor([0.0, 0.0, 0.15])

    def plan(i: int) -> torch.Tensor:
        cube = env.cube.pose.p
        if i < 20:  # above the cube, open
            return _towards(pick_env, cube + torch.tensor([0.0, 0.0, 0.08]), 1.0)
        if i < 35:  # down onto it, open
            return _towards(pick_env, cube, 1.0)
        if i < 45:  # close
            return _towards(pick_env, cube, -1.0)
        if i < 60:  # lift
            return _towards(pick_env, cube * torch.tensor([1.0, 1.0, 0.0]) + lift, -1.0)
        return _towards(pick_env, env.agent.tcp.pose.p, 1.0)  # open in place: the cube drops

    out = _run(pick_env, signals, plan, steps=75)
    grasped = out["is_grasped"].astype(bool)
    assert not grasped[:30].any()
    assert grasped[45:60].all()  # held while lifting (measured: ~53 N finger-cube force)
    assert not grasped[65:].any()
    assert np.all(out["robot_target_pairwise_force"][45:60] > 1.0)
    assert np.all(out["robot_target_pairwise_force"][:30] == 0)
    assert out["obj_at_goal"].dtype == np.float64 and set(np.unique(out["obj_at_goal"])) <= {0.0, 1.0}
    # as a pick episode: contact, grasped, dropped; never at the pick goal, so no success
    label, events = label_episode("pick", np.zeros(75, bool), out)
    assert events == ["contact", "grasped", "dropped"]
    assert label == "drop_failure"


@pytest.mark.sim
def test_driving_into_the_table_presses_only_fingers_which_are_not_robot_force(pick_env):
    pick_env.reset(seed=1)
    signals = EventSignals("cube")

    def plan(i: int) -> torch.Tensor:
        return torch.tensor([[0.0, 0.0, -1.0, 1.0]])  # straight down, gripper open, beside the cube

    def left_finger_force(e) -> float:
        return float(torch.linalg.norm(e.unwrapped.agent.finger1_link.get_net_contact_forces()))

    out = _run(pick_env, signals, plan, steps=10, probe=left_finger_force)
    # the fingertips hit the table (measured: 30-380 N) and stop the arm there; MS-HAB's robot
    # force leaves the fingers out, so it stays zero
    assert out["probe"].max() > 10
    assert np.all(out["robot_force"] == 0) and np.all(out["robot_cumulative_force"] == 0)


@pytest.mark.sim
def test_palm_pressed_onto_the_drawer_handle_is_robot_force_and_exceeds_the_open_limit():
    import gymnasium as gym

    from eve_gym.tasks import drawer
    env = gym.make("OpenDrawer-v1", obs_mode="state", control_mode="pd_ee_delta_pos", sim_backend="cpu")
    env.reset(seed=0)
    base = env.unwrapped
    assert isinstance(base, drawer.OpenDrawerEnv)
    signals = EventSignals("drawer", articulation=True)
    signals.reset()

    def plan(i: int) -> torch.Tensor:
        handle = base.handle_pose.p
        if i < 15:  # above the handle fin, gripper open
            return _towards(env, handle + torch.tensor([0.0, 0.0, 0.08]), 1.0)
        return _towards(env, handle - torch.tensor([0.0, 0.0, 0.1]), 1.0)  # fingers straddle, palm lands

    out = _run(env, signals, plan, steps=45)
    force, cumulative = out["robot_force"], out["robot_cumulative_force"]
    assert np.all(force[:15] == 0)  # free motion touches nothing
    assert force.max() > 100  # measured: ~300-800 N per step on the palm (panda_hand)
    np.testing.assert_allclose(cumulative, np.cumsum(force), rtol=1e-4)
    assert np.all(np.diff(cumulative) >= 0) and cumulative[-1] > cumulative[20] > 0
    assert cumulative[-1] >= 10_000  # MS-HAB's open limit, passed in ~35 steps of pressing
    label, events = label_episode("open", np.zeros(45, bool), out)
    assert label == "excessive_collision_failure"
    assert "exceeded_cumulative_force_limit" in events
    signals.reset()  # a new episode starts from zero
    again = signals.step(env, base.evaluate())
    torch.testing.assert_close(again["robot_cumulative_force"], again["robot_force"])
    env.close()
