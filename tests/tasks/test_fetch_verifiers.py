"""The verifiers on Fetch: joint-space candidates decoded and drawn on the head camera, the oracle's
phases (eve_gym.tasks.fetch_oracle) and its mobile primitives, on real ManiSkill3 envs."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import eve_gym.tasks.adapters  # noqa: F401  (registers eve_gym's envs, the Fetch subtasks among them)
from eve_gym.keys import CANDIDATES, EVE
from eve_gym.policies.base import PolicyMetadata
from eve_gym.robots.fetch_decoder import BASE_FORWARD_ROW, BASE_YAW_ROW, GRIPPER_ROW, FetchPrimitiveMapper
from eve_gym.tasks.adapters import TASKS, make_task_env
from eve_gym.tasks.fetch_home import REST_QPOS
from eve_gym.tasks.fetch_oracle import FETCH_PHASES
from eve_gym.verifiers.base import VerifierInput, verify
from eve_gym.verifiers.inputs import make_context_fn
from eve_gym.verifiers.oracle import OracleVerifier
from eve_gym.verifiers.pivot import render_pivot_image
from eve_gym.verifiers.primitive import PRIMITIVES


class _FetchPolicy:
    """Only the metadata the verifier input reads (what eve-train records for a Fetch policy)."""

    metadata = PolicyMetadata(chunk_size=16, n_action_steps=8, n_obs_steps=2, action_offset=1, action_dim=13,
                              obs_dim=45, control_mode="pd_joint_delta_pos", env_id="FetchPick-v1",
                              action_low=(-1.0,) * 13, action_high=(1.0,) * 13, gripper_index=-1)


def _info(chunks: np.ndarray) -> dict:
    return {EVE: {CANDIDATES: {"chunks": torch.as_tensor(chunks)[None]}}}


def _state(task, env) -> dict:
    return task.state(env.unwrapped, 0)


@pytest.mark.sim
def test_context_fn_decodes_fetch_candidates_on_the_head_camera() -> None:
    """make_context_fn on a Fetch task: paths from Fetch FK start at the simulator's TCP, the gripper
    row is 7 (not the policy's -1, the base yaw), the head camera is rendered and Pivot draws the paths
    on it; the oracle Pivot picks the candidate heading for its phase target, the oracle Primitive
    answers with a mapped chunk."""
    task, env = make_task_env("FetchPick-v1", "pd_joint_delta_pos")
    try:
        env.reset(seed=0)
        u = env.unwrapped
        policy = _FetchPolicy()
        ctx = make_context_fn(policy, task)
        state = _state(task, env)
        target, grip, phase = task.oracle(state)
        assert phase in FETCH_PHASES["pick"] and grip == 1.0
        q = u.agent.robot.get_qpos()[0].numpy().astype(np.float64)
        root = u.agent.robot.pose.raw_pose[0].numpy()
        mapper = FetchPrimitiveMapper(q, root, action_offset=1, n_action_steps=15)
        step = target - state["tcp"]
        toward, _ = mapper(step * min(1.0, 0.08 / np.linalg.norm(step)), 1.0, 16)
        away, _ = mapper(-step * min(1.0, 0.08 / np.linalg.norm(step)), 1.0, 16)
        turn = np.zeros((16, 13), np.float32)
        turn[:, BASE_YAW_ROW] = 0.5
        still = np.zeros((16, 13), np.float32)
        chunks = np.stack([still, away, turn, toward]).astype(np.float32)
        chunks[:, :, GRIPPER_ROW] = 1.0
        inp = ctx(u, 0, _info(chunks), step=0)
        assert inp.paths.shape == (4, 16, 3) and inp.gripper_index == GRIPPER_ROW
        tcp = u.agent.tcp.pose.p[0].numpy()
        np.testing.assert_allclose(inp.paths[:, 0], np.broadcast_to(tcp, (4, 3)), atol=1e-5)
        np.testing.assert_allclose(inp.paths[0], np.broadcast_to(tcp, (16, 3)), atol=1e-5)  # zero chunk: still
        assert isinstance(inp.primitive_mapper, FetchPrimitiveMapper)
        image = inp.images["fetch_head"]
        assert image.ndim == 3 and image.std() > 1
        drawn = render_pivot_image(inp, [0, 1, 2, 3], camera="fetch_head")
        assert (np.abs(drawn.astype(int) - image.astype(int)).sum(-1) > 0).mean() > 0.001
        out = verify(OracleVerifier("pivot", target_fn=task.oracle, num_paths=4, camera="fetch_head"), inp)
        assert out.choice == 3 and f"phase {phase}" in out.reasoning, out.reasoning
        prim = verify(OracleVerifier("primitive", target_fn=task.oracle, camera="fetch_head"), inp)
        assert not prim.abstained and prim.trajectory.shape == (16, 13), prim.reasoning
    finally:
        env.close()


@pytest.mark.sim
def test_oracle_pivot_drives_the_base_when_the_cube_is_out_of_reach() -> None:
    """With the base 0.5 m further back the phase is "approach", and the decoded base motion makes
    the oracle Pivot pick the candidate that drives forward over the arm's best reach."""
    task, env = make_task_env("FetchPick-v1", "pd_joint_delta_pos", render_mode=None)
    try:
        env.reset(seed=0)
        u = env.unwrapped
        q = u.agent.robot.get_qpos().clone()
        q[0, 0] -= 0.5 * torch.cos(q[0, 2])
        q[0, 1] -= 0.5 * torch.sin(q[0, 2])
        u.agent.robot.set_qpos(q)
        state = _state(task, env)
        target, _, phase = task.oracle(state)
        assert phase == "approach"
        qn = q[0].numpy().astype(np.float64)
        mapper = FetchPrimitiveMapper(qn, u.agent.robot.pose.raw_pose[0].numpy(), action_offset=1, n_action_steps=15)
        step = target - state["tcp"]
        reach, _ = mapper(step * min(1.0, 0.15 / np.linalg.norm(step)), 1.0, 16)
        drive = np.zeros((16, 13), np.float32)
        drive[:, BASE_FORWARD_ROW] = 0.5
        chunks = np.stack([np.zeros((16, 13), np.float32), reach, drive])
        chunks[:, :, GRIPPER_ROW] = 1.0
        inp = make_context_fn(_FetchPolicy(), task)(u, 0, _info(chunks), step=0)
        heading = np.array([np.cos(qn[2]), np.sin(qn[2])])
        assert (inp.paths[2, -1, :2] - inp.paths[2, 0, :2]) @ heading > 0.2  # the decoder moves the base
        out = verify(OracleVerifier("pivot", target_fn=task.oracle, num_paths=3, camera="fetch_head"), inp)
        assert out.choice == 2 and "phase approach" in out.reasoning, out.reasoning
    finally:
        env.close()


def test_oracle_primitive_scores_the_mobile_primitives() -> None:
    """Given a Fetch mapper, the oracle Primitive also weighs base and torso primitives by the TCP
    motion the model predicts, and answers with that primitive's one-row chunk."""
    q = REST_QPOS.astype(np.float64).copy()
    root = np.r_[0, 0, 0, 1, 0, 0, 0]
    mapper = FetchPrimitiveMapper(q, root, action_offset=1, n_action_steps=8)
    tcp = np.r_[mapper.kin.fk(mapper.q11)[0], 1, 0, 0, 0]
    extr = np.array([[0.0, -1, 0, 0], [0, 0, -1, 1.0], [1, 0, 0, 0.3]])  # a camera looking along +x
    for name in ("Turn Left", "Base Back"):
        target = tcp[:3] + mapper.mobile_displacements(16)[name]
        inp = VerifierInput("", {}, {"fetch_head": {"extrinsic_cv": extr}}, tcp, "pd_joint_delta_pos",
                            -np.ones(13), np.ones(13), primitive_mapper=mapper, state={},
                            meta={"chunk_size": 16, "action_offset": 1})
        out = verify(OracleVerifier("primitive", target_fn=lambda s, t=target: (t, None, "approach"),
                                    camera="fetch_head"), inp)
        assert out.choice_label == name, out.reasoning
        assert out.choice == len(PRIMITIVES) + list(mapper.mobile_primitives).index(name)
        rows = {"Turn Left": BASE_YAW_ROW, "Base Back": BASE_FORWARD_ROW}[name]
        assert out.mask.any(0).nonzero()[0].tolist() == [rows]


class _NoisyFetchPolicy(_FetchPolicy):
    """A ChunkPolicy on Fetch's 13 rows: arm noise, gripper open, head / torso / base still."""

    def sample(self, obs_history, num_samples, *, generator=None, noise=None):
        b, m = obs_history.shape[0], self.metadata
        out = torch.zeros(b, num_samples, m.chunk_size, m.action_dim)
        out[..., :7] = 0.3 * torch.randn(b, num_samples, m.chunk_size, 7, generator=generator)
        out[..., GRIPPER_ROW] = 1.0
        return out

    def guided_sample(self, obs_history, reference, *, guidance_scale, guidance_steps=None, mask=None,
                      generator=None, noise=None):
        from eve_gym.policies.base import GuidedSampleOutput

        x = self.sample(obs_history, 1, generator=generator)[:, 0]
        mk = torch.ones_like(x) if mask is None else mask.to(x.dtype)
        out = x + guidance_scale / (1.0 + guidance_scale) * mk * (reference - x)
        return GuidedSampleOutput(actions=out, max_abs=out.abs().amax((1, 2)))


@pytest.mark.sim
@pytest.mark.slow
def test_steered_fetch_stack_logs_fetch_phases() -> None:
    """The whole stack (make_steered, both oracles, every replan) on FetchPick-v1: each intervention
    is logged with a Fetch Pick phase and both oracles' answers, none of them an error."""
    from eve_gym.stack import make_steered
    from eve_gym.wrappers import nominal_chunk
    from eve_gym.wrappers.verifier_ensemble import intervention_log

    task, env = make_task_env("FetchPick-v1", "pd_joint_delta_pos")
    verifiers = [OracleVerifier(m, target_fn=task.oracle, camera="fetch_head") for m in ("pivot", "primitive")]
    env = make_steered(env, _NoisyFetchPolicy(), verifiers=verifiers, task=task, num_candidates=4,
                       triggers=("always",))
    try:
        _, info = env.reset(seed=0)
        _, _, _, _, info = env.step(nominal_chunk(info))
        log = intervention_log(env)
        assert len(log) == 2
        for entry in log:
            assert entry["phase"] in FETCH_PHASES["pick"], entry
            assert set(entry["choice"]) == {"oracle-pivot", "oracle-primitive"}, entry
        outputs = env.get_wrapper_attr("last_outputs")[0]
        assert all(o.error is None for o in outputs), [o.error for o in outputs]
    finally:
        env.close()


def _phases(env_id: str, steps: int = 200, every: int = 2) -> list[str]:
    """The oracle's phase along the scripted expert's rollout (consecutive repeats collapsed)."""
    from eve_gym.tasks.fetch_expert import FetchExpert

    task, env = make_task_env(env_id, "pd_joint_delta_pos", render_mode=None)
    try:
        env.reset(seed=0)
        expert, seen = FetchExpert(env), []
        for t in range(steps):
            if t % every == 0:
                phase = task.oracle(_state(task, env))[2]
                if not seen or seen[-1] != phase:
                    seen.append(phase)
            env.step(expert.act())
        return seen
    finally:
        env.close()


def _in_order(seen: list[str], wanted: list[str]) -> bool:
    it = iter(seen)
    return all(any(p == w for p in it) for w in wanted)


@pytest.mark.sim
@pytest.mark.parametrize("env_id, wanted", [
    ("FetchPick-v1", ["pre-grasp", "descend", "grasp", "lift", "return-to-rest"]),
    ("FetchOpen-v1", ["reach-handle", "descend", "grasp", "pull", "retreat", "return-to-rest"]),
])
def test_oracle_phases_follow_the_expert(env_id: str, wanted: list[str]) -> None:
    """Along the scripted expert's successful rollout the oracle's phases (what the intervention log
    records) come in the subtask's order and are all Fetch phase names."""
    seen = _phases(env_id)
    print(env_id, seen)
    assert set(seen) <= set(FETCH_PHASES[TASKS[env_id].subtask]), seen
    assert _in_order(seen, wanted), seen
