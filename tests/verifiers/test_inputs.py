"""The verifier input (eve_gym.verifiers.inputs): candidates read from the contract, rendered, decoded."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from eve_gym.tasks import TASKS
from eve_gym.tasks.gym_tasks import GYM_TASKS
from eve_gym.verifiers.inputs import build_verifier_input, make_context_fn, primitive_mapper_factory


def _meta(**kw):
    fields = dict(
        control_mode="pd_joint_delta_pos",
        action_low=[-2.0],
        action_high=[2.0],
        chunk_size=4,
        action_offset=1,
        n_action_steps=2,
        action_dim=1,
        gripper_index=None,
    )
    return SimpleNamespace(metadata=SimpleNamespace(**{**fields, **kw}))


def test_a_task_without_a_camera_gets_the_candidates_and_the_chunk_bookkeeping():
    policy = _meta()
    chunks = torch.arange(2 * 3 * 4, dtype=torch.float32).reshape(2, 3, 4, 1)
    info = {"eve": {"candidates": {"chunks": chunks}}}
    inp = make_context_fn(policy, GYM_TASKS["Pendulum-v1"])(None, 1, info, step=7)
    np.testing.assert_array_equal(inp.candidates, chunks[1].numpy())
    assert inp.images == {} and inp.paths is None and inp.primitive_mapper is None
    assert inp.meta == {
        "env_idx": 1,
        "task": "Pendulum-v1",
        "step": 7,
        "chunk_size": 4,
        "action_offset": 1,
        "n_action_steps": 2,
    }


def test_a_task_that_defines_context_fn_builds_its_own_input():
    own = object()
    task = SimpleNamespace(camera="base_camera", context_fn=lambda policy: own)
    assert make_context_fn(_meta(), task) is own


def test_the_primitive_mapper_fills_only_the_rows_executed_next():
    policy = _meta(control_mode="pd_ee_delta_pos", action_dim=4, gripper_index=-1, chunk_size=8, n_action_steps=4)
    mapper = primitive_mapper_factory(policy)(np.zeros(9), np.r_[0.0, 0, 0, 1, 0, 0, 0])
    traj, mask = mapper(np.array([0.0, 0.0, 0.02]), 1.0, 8)
    assert mask[1:5, :3].all() and mask[1:5, 3].all() and not mask[0].any() and not mask[5:].any()
    assert (traj[1:5, 2] > 0).all() and (traj[1:5, 3] == 1.0).all()
    with pytest.raises(ValueError, match="no primitive mapper for control mode 'pd_joint_pos'"):
        primitive_mapper_factory(_meta(control_mode="pd_joint_pos"))(np.zeros(9), np.zeros(7))(np.zeros(3), None, 4)


@pytest.mark.sim
def test_verifier_input_from_a_real_env_renders_and_decodes():
    from eve_gym.envs import make_env
    from eve_gym.policies.configuration import PolicyConfig
    from eve_gym.policies.diffusion.modeling_diffusion import DiffusionPolicy
    from eve_gym.robots.panda import EE_DELTA_POS_GAIN
    from eve_gym.robots.path_decoder import make_path_decoder
    from eve_gym.stack import make_steered

    keep = [i for i in range(42) if not 9 <= i < 18]
    policy = DiffusionPolicy(PolicyConfig(obs_dim_raw=42, obs_keep=keep, down_dims=[8, 16], num_inference_steps=2))
    task = TASKS["PickCube-v1"]
    env = make_steered(
        make_env("PickCube-v1", control_mode="pd_ee_delta_pos", max_episode_steps=20, sensor_size=128),
        policy,
        task=task,
        num_candidates=6,
        triggers=("never",),
    )
    try:
        _, info = env.reset(seed=0)
        decoder = make_path_decoder("pd_ee_delta_pos", gain=EE_DELTA_POS_GAIN)
        inp = build_verifier_input(
            task,
            env.unwrapped,
            0,
            info,
            policy=policy,
            decoder=decoder,
            mapper_factory=primitive_mapper_factory(policy),
        )
        img = inp.images["base_camera"]
        assert img.shape == (128, 128, 3) and img.dtype == np.uint8 and img.std() > 5
        assert inp.camera_params["base_camera"]["extrinsic_cv"].shape == (3, 4)
        assert inp.candidates.shape == (6, 16, 4) and inp.paths.shape == (6, 16, 3)
        np.testing.assert_allclose(inp.paths[:, 0], np.repeat(inp.tcp_pose[None, :3], 6, 0), atol=1e-6)
        assert set(inp.state) >= {"tcp", "obj", "goal", "is_grasped", "gripper_open"}
        traj, mask = inp.primitive_mapper(np.array([0.0, 0.0, 0.05]), None, 16)
        assert mask[1:9, :3].all() and not mask[0].any() and not mask[9:].any() and traj[1:9, 2].min() > 0
    finally:
        env.close()


class _Spy:
    """A verifier that keeps the inputs it was given and abstains; ``uses_images`` as constructed (absent: None)."""

    name, uses_candidates = "spy", True

    def __init__(self, uses_images: bool | None) -> None:
        if uses_images is not None:
            self.uses_images = uses_images
        self.inputs = []

    async def averify(self, inp):
        from eve_gym.verifiers.base import abstain

        self.inputs.append(inp)
        return abstain(self.name, "abstain")


@pytest.mark.sim
def test_a_stack_whose_verifiers_read_no_images_renders_none_and_gives_the_same_input_otherwise(monkeypatch):
    """The oracle's stack (every verifier ``uses_images = False``) captures no camera image; its inputs are the
    rendered inputs less ``images`` and ``depth``: the same camera parameters (as rendered), view metadata,
    paths, state and poses. A verifier that does not say (``uses_images`` absent) gets the images."""
    from mani_skill.sensors.camera import Camera

    from eve_gym.envs import make_env
    from eve_gym.policies.configuration import PolicyConfig
    from eve_gym.policies.diffusion.modeling_diffusion import DiffusionPolicy
    from eve_gym.stack import make_steered

    captures = []
    real_capture = Camera.capture
    monkeypatch.setattr(Camera, "capture", lambda self: (captures.append(self.config.uid), real_capture(self))[1])
    keep = [i for i in range(42) if not 9 <= i < 18]
    policy = DiffusionPolicy(PolicyConfig(obs_dim_raw=42, obs_keep=keep, down_dims=[8, 16], num_inference_steps=2))
    seen = {}
    for says in (False, None):
        spy = _Spy(says)
        env = make_steered(
            make_env("PickCube-v1", control_mode="pd_ee_delta_pos", max_episode_steps=20, sensor_size=128),
            policy,
            task=TASKS["PickCube-v1"],
            num_candidates=6,
            triggers=("always",),
            verifiers=[spy],
            seed=0,
        )
        try:
            captures.clear()
            env.reset(seed=0)
            env.step(np.zeros(env.action_space.shape, np.float32))
            seen[says] = (spy.inputs, list(captures))
        finally:
            env.close()
    (blind, blind_captures), (sighted, sighted_captures) = seen[False], seen[None]
    assert len(blind) == len(sighted) >= 2 and blind_captures == [] and "base_camera" in sighted_captures
    for a, b in zip(blind, sighted):
        assert a.images == {} and a.depth == {} and set(b.images) == {"base_camera", "base_camera:context"}
        assert b.images["base_camera"].std() > 5
        assert a.camera_params.keys() == b.camera_params.keys() == b.images.keys()
        for cam in b.camera_params:
            for k in ("intrinsic_cv", "extrinsic_cv"):
                np.testing.assert_array_equal(a.camera_params[cam][k], b.camera_params[cam][k])
        assert a.meta == b.meta and a.meta["view"]["framed"]
        np.testing.assert_array_equal(a.paths, b.paths)
        np.testing.assert_array_equal(a.tcp_pose, b.tcp_pose)
        assert a.state.keys() == b.state.keys()
        for k in a.state:
            np.testing.assert_array_equal(a.state[k], b.state[k])
