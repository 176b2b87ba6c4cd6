"""OpenPIAdapter: an object with openpi's infer(obs, *, noise=None) served to EVE (K candidates from K
noises, batched or by K calls; guided sampling through the exposed flow velocity), with the shipped pixel
flow policy as the pi0 stand-in; equal to the in-process policy, also over the wire."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from eve_gym.policies import fields, wire
from eve_gym.policies.base import PolicyMetadata
from eve_gym.policies.openpi_adapter import OpenPIAdapter, Pi0StandIn, openpi_stand_in
from eve_gym.policies.remote import RemoteChunkPolicy, RemotePolicyError
from eve_gym.policies.serve import PolicyServer


@pytest.fixture(scope="module")
def stand_in():
    return openpi_stand_in()  # batched, guided


@pytest.fixture(scope="module")
def case(stand_in):
    """A flat pixel history (B = 2, O = 2) of the shipped layout, its named fields, and a reference."""
    pol = stand_in.model.policy
    g = torch.Generator().manual_seed(0)
    hist = torch.cat(
        [torch.randn(2, 2, 25, generator=g), torch.randint(0, 256, (2, 2, pol.layout.image_dim), generator=g).float()],
        -1,
    )
    env = fields.EnvFields(pol.layout.dim, pol.layout, "put the red cube on the plate")
    ref = pol.sample(hist, 1, generator=torch.Generator().manual_seed(9))[:, 0] * 0.5
    return hist, env, fields.build_fields(stand_in.inputs, hist.numpy(), env), ref


def test_k_candidates_from_k_noises_equal_the_in_process_policy(stand_in, case):
    hist, _, obs, _ = case
    pol = stand_in.model.policy
    want = pol.sample(hist, 6, generator=torch.Generator().manual_seed(1))
    got = stand_in.sample(obs, 6, generator=torch.Generator().manual_seed(1))  # one batched infer
    torch.testing.assert_close(got, want, rtol=0, atol=0)
    calls = []

    class PlainInfer:  # openpi's Policy as served: infer only, one observation, noise (H, A)
        inner = Pi0StandIn(pol)

        def infer(self, obs, *, noise=None):
            calls.append(np.shape(noise))
            return self.inner.infer(obs, noise=noise)

    one_by_one = OpenPIAdapter(PlainInfer(), metadata=pol.metadata, inputs=stand_in.inputs)
    got = one_by_one.sample(obs, 6, generator=torch.Generator().manual_seed(1))
    assert calls == [(16, 4)] * 12  # B x K calls of one (H, A) noise, as openpi's Policy.infer takes it
    torch.testing.assert_close(got, want, rtol=0, atol=1e-5)  # batch-1 calls round differently
    assert getattr(one_by_one, "guided_sample", None) is None  # no velocity exposed: no guided sampling


@pytest.mark.parametrize("steps", [None, 4])
def test_guided_sampling_through_the_flow_velocity_equals_in_process(stand_in, case, steps):
    hist, _, obs, ref = case
    pol = stand_in.model.policy
    mask = torch.ones_like(ref, dtype=torch.bool)
    mask[:, 8:] = False
    kw = dict(guidance_scale=2.0, guidance_steps=steps, mask=mask)
    got = stand_in.guided_sample(obs, ref, generator=torch.Generator().manual_seed(2), **kw)
    want = pol.guided_sample(hist, ref, generator=torch.Generator().manual_seed(2), **kw)
    torch.testing.assert_close(got.actions, want.actions, rtol=0, atol=0)
    torch.testing.assert_close(got.max_abs, want.max_abs, rtol=0, atol=0)
    free = stand_in.guided_sample(obs, ref, guidance_scale=0.0, generator=torch.Generator().manual_seed(2))
    assert not torch.equal(free.actions, got.actions)  # the guidance moved the chunk


def test_served_by_eve_serve_policy_the_stand_in_equals_in_process_over_the_wire(stand_in, case):
    hist, env, _, ref = case
    pol = stand_in.model.policy
    with PolicyServer(stand_in, name="pi0 stand-in") as server:
        assert server.metadata[wire.META_METHODS] == ["infer", "sample", "guided_sample"]
        assert set(server.metadata[wire.META_INPUTS]) == {"observation/image", "observation/state", "prompt"}
        remote = RemoteChunkPolicy(server.url)
        try:
            remote.bind_fields(env)
            g_remote, g_local = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
            torch.testing.assert_close(
                remote.sample(hist, 40, generator=g_remote), pol.sample(hist, 40, generator=g_local), rtol=0, atol=0
            )
            got = remote.guided_sample(hist, ref, guidance_scale=1.0, generator=g_remote)
            want = pol.guided_sample(hist, ref, guidance_scale=1.0, generator=g_local)
            torch.testing.assert_close(got.actions, want.actions, rtol=0, atol=0)
            with pytest.raises(RemotePolicyError, match="'observation/image' must have shape"):
                remote._request(
                    {
                        **remote._obs(hist.numpy()),
                        "observation/image": np.zeros((2, 2, 8, 8, 3), np.uint8),
                        wire.METHOD: "sample",
                        wire.NUM_SAMPLES: 1,
                    }
                )
        finally:
            remote.close()


def test_a_model_that_returns_the_wrong_chunk_is_an_error_frame_not_a_crash(case):
    _, env, obs, _ = case

    class Wrong:
        def infer(self, obs, *, noise=None):
            return {"actions": np.zeros((3, 4), np.float32)}

    meta = PolicyMetadata(16, 8, 2, 1, 4, 12313, "pd_ee_delta_pos", "X-v1", (-1.0,) * 4, (1.0,) * 4)
    adapter = OpenPIAdapter(Wrong(), metadata=meta, inputs=fields.pixel_inputs(env.layout, 2))
    with pytest.raises(ValueError, match=r"returned actions \(3, 4\), expected \(16, 4\)"):
        adapter.sample(fields.build_fields(adapter.inputs, case[0].numpy()[:1], env), 1)
    server = PolicyServer(adapter)
    reply = server._answer(wire.packb({**fields.build_fields(adapter.inputs, case[0].numpy()[:1], env, batched=False)}))
    assert isinstance(reply, str) and "expected (16, 4)" in reply and server.num_errors == 1
    with pytest.raises(TypeError, match="openpi's infer"):
        OpenPIAdapter(object(), metadata=meta, inputs=adapter.inputs)


def test_a_model_whose_noise_is_wider_than_its_actions_gets_noises_of_its_own_shape():
    """pi0 pads actions to 32 dims: its noise is (H, 32) and its output transforms cut the robot's A."""

    class Padded:
        num_steps = 4

        def infer(self, obs, *, noise=None):
            return {"actions": np.asarray(noise)[..., :2] * 0.5}

        def flow_velocity(self, obs, x_t, t):
            return x_t  # openpi's time: x <- x - v / n shrinks the noise toward 0

        def to_model_actions(self, a):
            return torch.nn.functional.pad(a * 2.0, (0, 4))

        def from_model_actions(self, x):
            return x[..., :2] * 0.5

    meta = PolicyMetadata(4, 2, 1, 0, 2, 3, "pd_ee_delta_pos", "X-v1", (-1.0, -1.0), (1.0, 1.0))
    inputs = {"observation/state": fields.InputSpec("observation/state", "state", (3,))}
    adapter = OpenPIAdapter(Padded(), metadata=meta, inputs=inputs, batched=True, noise_shape=(4, 6))
    obs = {"observation/state": np.zeros((2, 3), np.float32)}
    noise = torch.randn(2, 3, 4, 6, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(adapter.sample(obs, 3, noise=noise), noise[..., :2] * 0.5)
    out = adapter.guided_sample(obs, torch.ones(2, 4, 2), guidance_scale=1.0, generator=torch.Generator())
    assert out.actions.shape == (2, 4, 2) and torch.isfinite(out.actions).all()
    with pytest.raises(ValueError, match="noise_shape"):
        OpenPIAdapter(Padded(), metadata=meta, inputs=inputs, noise_shape=(4, 1))


def test_openpis_plain_infer_with_a_noise_reaches_the_model(stand_in, case):
    """A plain infer request of one env with ``eve/noise`` (H, A): the model's infer gets that noise."""
    hist, env, _, _ = case
    server = PolicyServer(stand_in)
    req = fields.build_fields(stand_in.inputs, hist.numpy()[:1], env, batched=False)
    noise = np.random.default_rng(0).normal(size=(16, 4)).astype(np.float32)
    reply = wire.unpackb(server._answer(wire.packb({**req, wire.NOISE: noise})))
    want = stand_in.model.policy.sample(hist[:1], 1, noise=torch.from_numpy(noise)[None, None])[0, 0]
    torch.testing.assert_close(torch.from_numpy(np.array(reply[wire.ACTIONS])), want, rtol=0, atol=0)
    bad = server._answer(wire.packb({**req, wire.NOISE: np.zeros((3, 16, 4), np.float32)}))
    assert isinstance(bad, str) and "does not fit 1 env" in bad
