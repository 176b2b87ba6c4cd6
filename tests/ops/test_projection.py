"""Tests for the robot maths (eve_gym.ops camera, ee_control; eve_gym.robots panda, path_decoder): pure maths first,
then checks against real ManiSkill3 envs."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from eve_gym.ops.camera import project_points
from eve_gym.ops.ee_control import displacement_to_ee_actions, integrate_ee_delta_pos
from eve_gym.robots.panda import EE_DELTA_POS_GAIN, JOINT_DELTA_POS_GAIN, PandaKinematics
from eve_gym.robots.path_decoder import SUPPORTED_CONTROL_MODES, make_path_decoder

# Quaternion (wxyz) of +90 degrees about world z: root x -> world y, root y -> world -x.
QUAT_Z90 = np.array([math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)])
PANDA_REST = np.array([0.0, np.pi / 8, 0, -5 * np.pi / 8, 0, 3 * np.pi / 4, np.pi / 4, 0.04, 0.04])
PICKCUBE_BASE = np.array([-0.615, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0])


@pytest.fixture(scope="module")
def kin() -> PandaKinematics:
    return PandaKinematics()


def _camera() -> tuple[np.ndarray, np.ndarray]:
    """A 128x128 camera at (0.3, 0, 0.6) looking down at the origin, OpenCV convention."""
    K = np.array([[64.0, 0, 63.5], [0, 64.0, 62.0], [0, 0, 1]])
    eye, target = np.array([0.3, 0.0, 0.6]), np.zeros(3)
    z = (target - eye) / np.linalg.norm(target - eye)  # optical axis
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    rot = np.stack([x, y, z])  # rows: camera axes in world
    return K, np.hstack([rot, (-rot @ eye)[:, None]])


# --------------------------------------------------------------------------------------------- #
# Pure: projection
# --------------------------------------------------------------------------------------------- #
def test_project_points_optical_axis_lands_on_principal_point():
    K, E = _camera()
    eye, target = np.array([0.3, 0.0, 0.6]), np.zeros(3)
    pts = eye + np.outer([0.2, 0.5, 3.0], target - eye)
    np.testing.assert_allclose(project_points(pts, K, E), np.tile([63.5, 62.0], (3, 1)), atol=1e-9)


def test_project_points_behind_camera_is_nan():
    K, E = _camera()
    eye = np.array([0.3, 0.0, 0.6])
    pts = np.stack([eye - 0.5 * (np.zeros(3) - eye), eye, np.zeros(3)])  # behind, at, in front
    uv = project_points(pts, K, E)
    assert np.isnan(uv[:2]).all()
    assert np.isfinite(uv[2]).all()


def test_project_points_torch_matches_numpy_and_batches():
    K, E = _camera()
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.2, 0.2, (2, 5, 3))
    uv_np = project_points(pts, K, E)
    uv_t = project_points(torch.as_tensor(pts), torch.as_tensor(K), torch.as_tensor(E))
    assert isinstance(uv_t, torch.Tensor) and uv_t.shape == (2, 5, 2)
    torch.testing.assert_close(uv_t, torch.as_tensor(uv_np), rtol=0, atol=1e-9)
    # Batched cameras (ManiSkill's (num_envs, 3, 3) / (num_envs, 3, 4)) lead the points.
    uv_b = project_points(pts, np.stack([K, K]), np.stack([E, E]))
    np.testing.assert_allclose(uv_b, uv_np, atol=1e-9)


def test_project_points_rejects_mismatched_camera_batch():
    K, E = _camera()
    with pytest.raises(ValueError, match="camera batch dims"):
        project_points(np.zeros((3, 3)), np.stack([K, K]), np.stack([E, E]))


# --------------------------------------------------------------------------------------------- #
# Pure: end-effector delta control
# --------------------------------------------------------------------------------------------- #
@pytest.mark.parametrize("backend", ["numpy", "torch"])
def test_integrate_ee_delta_pos_constant_action_integrates_exactly(backend):
    start = np.array([0.1, -0.2, 0.3])
    actions = np.tile([0.5, -0.25, 1.0, -1.0], (6, 1))
    if backend == "torch":
        start, actions = torch.as_tensor(start), torch.as_tensor(actions)
    path = integrate_ee_delta_pos(start, actions, gain=0.4, scale=0.1, base_quat_wxyz=QUAT_Z90)
    step_world = 0.4 * 0.1 * np.array([0.25, 0.5, 1.0])  # root (0.5, -0.25, 1) turned by +90 z
    expected = np.array([0.1, -0.2, 0.3]) + np.arange(7)[:, None] * step_world
    np.testing.assert_allclose(np.asarray(path), expected, atol=1e-12)


def test_integrate_ee_delta_pos_clips_and_batches():
    rng = np.random.default_rng(1)
    starts, actions = rng.normal(size=(3, 3)), rng.uniform(-3, 3, (3, 5, 7))
    batched = integrate_ee_delta_pos(starts, actions, gain=0.39)
    for i in range(3):
        single = integrate_ee_delta_pos(starts[i], np.clip(actions[i], -1, 1), gain=0.39)
        np.testing.assert_allclose(batched[i], single, atol=1e-12)
    assert batched.shape == (3, 6, 3)


@pytest.mark.parametrize("backend", ["numpy", "torch"])
def test_displacement_to_ee_actions_round_trips_through_integration(backend):
    disp = np.array([0.03, -0.05, 0.02])
    arg = torch.as_tensor(disp) if backend == "torch" else disp
    traj, mask = displacement_to_ee_actions(
        arg, 8, gain=0.4, base_quat_wxyz=QUAT_Z90, action_dim=7, gripper_cmd=-1.0
    )
    assert traj.shape == (8, 7) and mask.shape == (8, 7)
    assert str(traj.dtype).endswith("float32") and str(mask.dtype).endswith("bool")
    assert np.asarray(mask[0]).tolist() == [True, True, True, False, False, False, True]
    assert (np.asarray(traj)[:, -1] == -1.0).all() and (np.asarray(traj)[:, 3:6] == 0).all()
    path = integrate_ee_delta_pos(np.zeros(3), np.asarray(traj), gain=0.4, base_quat_wxyz=QUAT_Z90)
    np.testing.assert_allclose(path[-1], disp, atol=1e-7)


def test_displacement_to_ee_actions_clips_unreachable_displacement():
    traj, mask = displacement_to_ee_actions(np.array([1.0, 0.0, 0.0]), 4, gain=0.4)
    assert np.asarray(traj)[:, 0].tolist() == [1.0] * 4
    assert not mask[:, -1].any()


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(H=0, gain=0.4), "`H`"),
        (dict(H=4, gain=0.0), "`gain`"),
        (dict(H=4, gain=0.4, action_dim=2), "`action_dim`"),
        (dict(H=4, gain=0.4, gripper_index=1), "`gripper_index`"),
    ],
)
def test_displacement_to_ee_actions_rejects_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        displacement_to_ee_actions(np.zeros(3), **kwargs)


# --------------------------------------------------------------------------------------------- #
# Pure: kinematics and decoding
# --------------------------------------------------------------------------------------------- #
def test_panda_kinematics_jacobian_matches_finite_differences(kin):
    q = PANDA_REST[:7] + np.random.default_rng(2).uniform(-0.3, 0.3, 7)
    jac = kin.jacobian(q)
    eps = 1e-6
    for j in range(7):
        dq = np.zeros(7)
        dq[j] = eps
        fd = (kin.fk(q + dq)[0] - kin.fk(q - dq)[0]) / (2 * eps)
        np.testing.assert_allclose(jac[:3, j], fd, atol=1e-7)


def test_tcp_path_from_joint_deltas_zero_actions_stay_put_and_batches(kin):
    path = kin.tcp_path_from_joint_deltas(PANDA_REST, np.zeros((4, 8)), PICKCUBE_BASE)
    np.testing.assert_allclose(path, np.tile(kin.fk(PANDA_REST)[0] + PICKCUBE_BASE[:3], (5, 1)))
    rng = np.random.default_rng(3)
    acts = rng.uniform(-1, 1, (3, 4, 8))
    batched = kin.tcp_path_from_joint_deltas(
        torch.as_tensor(PANDA_REST), torch.as_tensor(acts), torch.as_tensor(PICKCUBE_BASE)
    )
    assert isinstance(batched, torch.Tensor) and batched.shape == (3, 5, 3)
    for i in range(3):
        single = kin.tcp_path_from_joint_deltas(PANDA_REST, acts[i], PICKCUBE_BASE)
        np.testing.assert_allclose(batched[i].numpy(), single, atol=1e-12)


@pytest.mark.parametrize("hold_orientation", [True, False])
def test_displacement_to_joint_actions_reaches_the_displacement_in_the_model(kin, hold_orientation):
    disp = np.array([0.04, -0.03, 0.05])
    traj, mask = kin.displacement_to_joint_actions(
        PANDA_REST, disp, 8, PICKCUBE_BASE, gripper_cmd=1.0, hold_orientation=hold_orientation
    )
    assert traj.shape == (8, 8) and traj.dtype == np.float32 and mask.all()
    assert np.abs(traj).max() <= 1.0
    path = kin.tcp_path_from_joint_deltas(PANDA_REST, traj, PICKCUBE_BASE)
    np.testing.assert_allclose(path[-1] - path[0], disp, atol=1e-3)
    if hold_orientation:
        q_end = PANDA_REST[:7] + JOINT_DELTA_POS_GAIN * 0.1 * traj[:, :7].astype(np.float64).sum(0)
        quat0, quat1 = kin.fk(PANDA_REST)[1], kin.fk(q_end)[1]
        assert abs(float(quat0 @ quat1)) > math.cos(0.02 / 2)  # within ~0.02 rad


def test_make_path_decoder_rejects_unknown_mode_naming_supported_ones():
    with pytest.raises(ValueError, match="pd_ee_delta_pos, pd_ee_delta_pose, pd_joint_delta_pos"):
        make_path_decoder("pd_joint_vel", gain=0.4)
    assert set(SUPPORTED_CONTROL_MODES) == {"pd_ee_delta_pos", "pd_ee_delta_pose", "pd_joint_delta_pos"}


@pytest.mark.parametrize("mode", SUPPORTED_CONTROL_MODES)
def test_path_decoder_matches_the_underlying_model(kin, mode):
    rng = np.random.default_rng(4)
    adim = {"pd_ee_delta_pos": 4, "pd_ee_delta_pose": 7, "pd_joint_delta_pos": 8}[mode]
    chunks = rng.uniform(-1, 1, (5, 6, adim))
    base = np.r_[-0.615, 0.1, 0.0, QUAT_Z90]
    tcp_pose = np.r_[0.0, 0.1, 0.2, 0.0, 1.0, 0.0, 0.0]
    decode = make_path_decoder(mode, gain=0.39, kinematics=kin)
    paths = decode(chunks, tcp_pose, PANDA_REST, base)
    assert paths.shape == (5, 7, 3)
    for i in range(5):
        if mode == "pd_joint_delta_pos":
            ref = kin.tcp_path_from_joint_deltas(PANDA_REST, chunks[i], base, gain=0.39)
        else:
            ref = integrate_ee_delta_pos(tcp_pose[:3], chunks[i], gain=0.39, base_quat_wxyz=base[3:])
        np.testing.assert_allclose(paths[i], ref, atol=1e-12)
    paths_t = decode(
        torch.as_tensor(chunks), torch.as_tensor(tcp_pose), torch.as_tensor(PANDA_REST), torch.as_tensor(base)
    )
    assert isinstance(paths_t, torch.Tensor)
    np.testing.assert_allclose(paths_t.numpy(), paths, atol=1e-9)


# --------------------------------------------------------------------------------------------- #
# Real ManiSkill3 envs
# --------------------------------------------------------------------------------------------- #
def _make(control_mode: str, obs_mode: str = "state"):
    import gymnasium as gym
    import mani_skill.envs  # noqa: F401  (registers the envs; a core dependency: never skipped)
    return gym.make(
        "PickCube-v1", obs_mode=obs_mode, control_mode=control_mode, sim_backend="cpu", render_backend="cpu"
    )


@pytest.fixture
def joint_env():
    env = _make("pd_joint_delta_pos")
    yield env
    env.close()


@pytest.fixture
def ee_env():
    env = _make("pd_ee_delta_pos")
    yield env
    env.close()


def _tcp(env) -> np.ndarray:
    return env.unwrapped.agent.tcp.pose.p[0].cpu().numpy().astype(np.float64)


def _qpos(env) -> np.ndarray:
    return env.unwrapped.agent.robot.get_qpos()[0].cpu().numpy().astype(np.float64)


def _base(env) -> np.ndarray:
    return env.unwrapped.agent.robot.pose.raw_pose[0].cpu().numpy().astype(np.float64)


def _smooth_actions(steps: int, adim: int, amp: float, seed: int) -> np.ndarray:
    """Smooth commands (random-phase sinusoids, periods 24-48 steps), like demos; gripper open."""
    rng = np.random.default_rng(seed)
    t = np.arange(steps)[:, None]
    acts = amp * np.sin(2 * np.pi * t / rng.uniform(24, 48, adim) + rng.uniform(0, 2 * np.pi, adim))
    acts[:, -1] = 1.0
    return acts.astype(np.float32)


@pytest.mark.sim
def test_panda_kinematics_fk_matches_agent_tcp_pose(joint_env, kin):
    joint_env.reset(seed=0)
    base = _base(joint_env)
    np.testing.assert_allclose(base, PICKCUBE_BASE, atol=1e-6)
    for action in _smooth_actions(10, 8, 0.8, seed=0):
        joint_env.step(action)
        pos, quat = kin.fk(_qpos(joint_env))
        world = pos + base[:3]  # base orientation is the identity in PickCube-v1
        tcp = joint_env.unwrapped.agent.tcp.pose.raw_pose[0].cpu().numpy().astype(np.float64)
        np.testing.assert_allclose(world, tcp[:3], atol=1e-5)
        assert abs(float(quat @ tcp[3:])) > 1 - 1e-5  # same rotation, up to the sign of q


@pytest.mark.sim
def test_projected_tcp_lands_on_the_gripper_mask():
    env = _make("pd_ee_delta_pos", obs_mode="rgb+segmentation")
    try:
        obs, _ = env.reset(seed=0)
        names = {
            "panda_hand",
            "panda_leftfinger",
            "panda_rightfinger",
            "panda_leftfinger_pad",
            "panda_rightfinger_pad",
        }
        ids = [i for i, obj in env.unwrapped.segmentation_id_map.items() if obj.name in names]
        assert len(ids) == len(names)
        dists = []
        for action in ([0, 0, 0, -1], [0.5, 0.5, 0.3, -1], [-0.5, -0.8, 0.0, -1]):
            for _ in range(4):  # the gripper closes, so the TCP sits between touching pads
                obs, *_ = env.step(np.asarray(action, np.float32))
            param = obs["sensor_param"]["base_camera"]
            uv = project_points(env.unwrapped.agent.tcp.pose.p, param["intrinsic_cv"], param["extrinsic_cv"])[
                0
            ].numpy()
            seg = obs["sensor_data"]["base_camera"]["segmentation"][0, ..., 0].numpy()
            rows, cols = np.nonzero(np.isin(seg, ids))
            assert len(rows) > 20
            dists.append(np.hypot(cols - uv[0], rows - uv[1]).min())
        assert max(dists) <= 1.0, dists
    finally:
        env.close()


@pytest.mark.sim
def test_ee_delta_integration_predicts_real_8_step_endpoints(ee_env):
    ee_env.reset(seed=1)
    base = _base(ee_env)
    acts = _smooth_actions(24, 4, 0.25, seed=1)  # demo-sized commands
    path = [_tcp(ee_env)]
    for a in acts:
        ee_env.step(a)
        path.append(_tcp(ee_env))
    errs = [
        np.linalg.norm(
            integrate_ee_delta_pos(path[s], acts[s : s + 8], gain=EE_DELTA_POS_GAIN, base_quat_wxyz=base[3:])[
                -1
            ]
            - path[s + 8]
        )
        for s in range(0, 17)
    ]
    # NOTE: the residual (up to ~1 cm here) is the arm lagging a changing command; see the
    # module docstring. Demos' smaller x/y commands are predicted to ~3 mm.
    assert max(errs) < 0.012 and np.median(errs) < 0.01, np.round(errs, 4)
    assert np.linalg.norm(path[8] - path[0]) > 0.03  # the TCP really moved


@pytest.mark.sim
def test_joint_delta_path_decoding_predicts_the_realised_tcp_path(joint_env, kin):
    joint_env.reset(seed=2)
    decode = make_path_decoder("pd_joint_delta_pos", gain=JOINT_DELTA_POS_GAIN, kinematics=kin)
    acts = _smooth_actions(16, 8, 0.3, seed=2)
    for start in (0, 8):  # from rest, then mid-motion
        tcp_pose = joint_env.unwrapped.agent.tcp.pose.raw_pose[0].cpu().numpy()
        pred = decode(acts[None, start : start + 8], tcp_pose, _qpos(joint_env), _base(joint_env))[0]
        real = [_tcp(joint_env)]
        for a in acts[start : start + 8]:
            joint_env.step(a)
            real.append(_tcp(joint_env))
        err = np.linalg.norm(pred - np.asarray(real), axis=-1)
        assert err.max() < 0.012, np.round(err, 4)
        assert np.linalg.norm(real[-1] - real[0]) > 0.04  # the arm really moved


@pytest.mark.sim
@pytest.mark.parametrize("disp", [(0.05, -0.04, 0.06), (-0.06, 0.05, -0.05)])
def test_displacement_to_ee_actions_moves_the_real_tcp(ee_env, disp):
    ee_env.reset(seed=3)
    disp = np.asarray(disp)
    traj, _ = displacement_to_ee_actions(
        disp, 8, gain=EE_DELTA_POS_GAIN, base_quat_wxyz=_base(ee_env)[3:], gripper_cmd=1.0
    )
    start = _tcp(ee_env)
    for a in traj:
        ee_env.step(a)
    moved = _tcp(ee_env) - start
    assert np.linalg.norm(moved - disp) < 0.15 * np.linalg.norm(disp), moved


@pytest.mark.sim
def test_displacement_to_joint_actions_moves_the_real_tcp(joint_env, kin):
    joint_env.reset(seed=4)
    disp = np.array([0.05, 0.04, -0.06])
    traj, _ = kin.displacement_to_joint_actions(_qpos(joint_env), disp, 8, _base(joint_env), gripper_cmd=1.0)
    start = _tcp(joint_env)
    for a in traj:
        joint_env.step(a)
    moved = _tcp(joint_env) - start
    assert np.linalg.norm(moved - disp) < 0.15 * np.linalg.norm(disp), moved
