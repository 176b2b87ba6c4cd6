"""Named observation fields on the wire (eve_gym.policies.fields): declarations, refusals, the client's
request building, a pixel policy served on named uint8 images + state + prompt (batched, plain infer
only, another image size), bad replies as counted faults, and eve-eval refusing before the first episode."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import uuid
from pathlib import Path

import numpy as np
import pytest
import torch

from eve_gym.pixels import PixelLayout
from eve_gym.policies import fields, wire
from eve_gym.policies.fields import EnvFields, check_inputs, parse_inputs
from eve_gym.policies.remote import RemoteChunkPolicy, RemotePolicyError
from eve_gym.policies.serve import PolicyServer
from eve_gym.policies.vision import make_pixel_policy
from eve_gym.testing import ScriptedPolicy
from eve_gym.testing.policy_servers import ScriptedServer

REPO = Path(__file__).resolve().parents[2]
SCRIPTED = ScriptedPolicy(chunk_size=4, n_action_steps=2)


def meta(methods=("infer", "sample", "guided_sample")) -> bytes:
    return wire.packb(
        {
            wire.META_PROTOCOL: 1,
            wire.META_SERVER_ID: uuid.uuid4().hex,
            wire.META_METADATA: dataclasses.asdict(SCRIPTED.metadata),
            wire.META_METHODS: list(methods),
            wire.META_RNG: ["seed"],
        }
    )


LAYOUT = PixelLayout(5, (16, 16, 3))
PIXEL_ENV = EnvFields(LAYOUT.dim, LAYOUT, "put the red cube on the plate")
ENC = {"feature_dim": 8, "channels": 4, "num_keypoints": 2}


@pytest.fixture(scope="module")
def pixel_policy():
    """A small random pixel flow policy (O = 2, H = 16, A = 2): the shipped pixel policies' class."""
    torch.manual_seed(0)
    return make_pixel_policy(
        LAYOUT,
        policy_type="flow_matching",
        action_dim=2,
        action_low=[-1, -1],
        action_high=[1, 1],
        down_dims=[8, 16],
        num_inference_steps=3,
        encoder=ENC,
    ).eval()


def pixel_hist(b: int = 2, o: int = 2, seed: int = 0) -> torch.Tensor:
    """(B, O, D) flat pixel observations as the env gives them: proprioception, then uint8 values as floats."""
    g = torch.Generator().manual_seed(seed)
    prop = torch.randn(b, o, LAYOUT.proprio_dim, generator=g)
    img = torch.randint(0, 256, (b, o, LAYOUT.image_dim), generator=g).float()
    return torch.cat([prop, img], -1)


# ---------------------------------------------------------------------- declarations and refusals
def test_resize_with_pad_gives_openpis_pixels():
    from openpi_client.image_tools import resize_with_pad

    rng = np.random.default_rng(0)
    for shape, size in (((2, 3, 64, 64, 3), (224, 224)), ((48, 64, 3), (224, 224)), ((64, 64, 3), (32, 40))):
        img = rng.integers(0, 256, shape, dtype=np.uint8)
        got = fields.resize_with_pad(img, *size)
        assert got.shape == (*shape[:-3], *size, 3) and got.dtype == np.uint8
        np.testing.assert_array_equal(got, resize_with_pad(img, *size))
    img = rng.integers(0, 256, (64, 64, 3), dtype=np.uint8)
    assert fields.resize_with_pad(img, 64, 64) is img


@pytest.mark.parametrize(
    "declared, match",
    [
        ({}, "non-empty map"),
        ({"observation/image": {"type": "video"}}, "'type' must be"),
        ({"observation/image": {"type": "image", "shape": [64, 64]}}, "H x W x 3"),
        ({"observation/state": {"type": "state", "shape": [25], "frames": 0}}, "'frames' must be"),
        ({"observation/state": {"type": "state", "shape": [2, 3]}}, r"shape \[P\]"),
    ],
)
def test_a_bad_declaration_is_refused_naming_the_key(declared, match):
    with pytest.raises(ValueError, match=match):
        parse_inputs(declared)


@pytest.mark.parametrize(
    "declared, match",
    [
        (
            {"observation/wrist_image": {"type": "image", "shape": [224, 224, 3]}},
            r"'observation/wrist_image': the env has no such camera \(it renders policy_camera\)",
        ),
        (
            {"observation/images/base_camera": {"type": "image", "shape": [64, 64, 3]}},
            "'observation/images/base_camera'",
        ),
        ({"observation/image": {"type": "image", "shape": [2048, 2048, 3]}}, "image size 2048 x 2048 cannot be given"),
        ({"observation/state": {"type": "state", "shape": [42]}}, "42 state entries; the env's proprioception has 5"),
        ({"observation/state": {"type": "state", "shape": [5], "frames": 3}}, "3 frames; .* n_obs_steps = 2"),
    ],
)
def test_a_key_the_env_cannot_give_is_refused_in_one_line(declared, match):
    with pytest.raises(ValueError, match=match) as e:
        check_inputs(parse_inputs(declared), PIXEL_ENV, 2)
    assert "\n" not in str(e.value)


def test_what_the_env_gives_passes_and_state_tasks_have_no_camera():
    ok = {
        "observation/image": {"type": "image", "shape": [224, 224, 3]},  # resized, any size up to the bound
        "observation.images.policy_camera": {"type": "image", "shape": [16, 16, 3], "frames": 2},  # LeRobot's
        "observation/state": {"type": "state", "shape": [5], "frames": 2},
        "prompt": {"type": "prompt"},
    }
    check_inputs(parse_inputs(ok), PIXEL_ENV, 2)
    with pytest.raises(ValueError, match="no camera: a state task"):
        check_inputs(parse_inputs({"observation/image": ok["observation/image"]}), EnvFields(42), 2)
    with pytest.raises(ValueError, match="no language instruction"):
        check_inputs(parse_inputs({"prompt": {"type": "prompt"}}), EnvFields(42), 2)


def test_the_request_is_built_from_the_declared_keys_and_the_pixel_server_inverts_it():
    hist = pixel_hist().numpy()
    inputs = fields.pixel_inputs(LAYOUT, 2)
    req = fields.build_fields(inputs, hist, PIXEL_ENV)
    assert req["observation/image"].shape == (2, 2, 16, 16, 3) and req["observation/image"].dtype == np.uint8
    assert req["observation/state"].shape == (2, 2, 5) and req["prompt"] == PIXEL_ENV.instruction
    assert fields.validate_fields(req, inputs, batched=True) == 2
    np.testing.assert_array_equal(fields.flat_from_fields(req, inputs, LAYOUT), hist)
    # openpi's LIBERO shape: the latest frame, no frame axis, unbatched, at 224 x 224
    libero = parse_inputs(
        {
            "observation/image": {"type": "image", "shape": [224, 224, 3]},
            "observation/state": {"type": "state", "shape": [5]},
            "prompt": {"type": "prompt"},
        }
    )
    one = fields.build_fields(libero, hist[:1], PIXEL_ENV, batched=False)
    assert one["observation/image"].shape == (224, 224, 3) and one["observation/state"].shape == (5,)
    np.testing.assert_array_equal(one["observation/state"], hist[0, -1, :5])
    assert fields.validate_fields(one, libero) is None
    with pytest.raises(ValueError, match=r"'observation/image' must be uint8, got dtype float32"):
        fields.validate_fields({**one, "observation/image": one["observation/image"].astype(np.float32)}, libero)
    with pytest.raises(ValueError, match="request has no 'prompt'"):
        fields.validate_fields({k: v for k, v in one.items() if k != "prompt"}, libero)
    with pytest.raises(ValueError, match=r"must have shape \(B, 224, 224, 3\) in a batched request"):
        fields.validate_fields(one, libero, batched=True)


# ---------------------------------------------------------------------- a pixel policy on named fields
def test_a_pixel_policy_on_named_uint8_fields_equals_in_process(pixel_policy):
    hist = pixel_hist()
    m = pixel_policy.metadata
    with PolicyServer(pixel_policy, name="pixel") as server:
        assert server.metadata[wire.META_INPUTS]["observation/image"] == {
            "type": "image",
            "shape": [16, 16, 3],
            "frames": 2,
            "dtype": "uint8",
            "camera": "policy_camera",
        }
        assert set(server.metadata[wire.META_INPUTS]) == {"observation/image", "observation/state", "prompt"}
        remote = RemoteChunkPolicy(server.url)
        try:
            with pytest.raises(RemotePolicyError, match="call bind_env"):
                remote.sample(hist, 2)
            remote.bind_fields(PIXEL_ENV)
            g_remote, g_local = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
            torch.testing.assert_close(
                remote.sample(hist, 5, generator=g_remote),
                pixel_policy.sample(hist, 5, generator=g_local),
                rtol=0,
                atol=0,
            )
            ref = torch.rand(2, m.chunk_size, m.action_dim, generator=torch.Generator().manual_seed(1)) - 0.5
            got = remote.guided_sample(hist, ref, guidance_scale=2.0, generator=g_remote)
            want = pixel_policy.guided_sample(hist, ref, guidance_scale=2.0, generator=g_local)
            torch.testing.assert_close(got.actions, want.actions, rtol=0, atol=0)
            assert torch.equal(g_remote.get_state(), g_local.get_state())
            # an old client's flattened request is still served, with the same chunks
            remote.inputs = None
            torch.testing.assert_close(
                remote.sample(hist, 3, generator=torch.Generator().manual_seed(4)),
                pixel_policy.sample(hist, 3, generator=torch.Generator().manual_seed(4)),
                rtol=0,
                atol=0,
            )
            assert remote.stats["server_errors"] == 0 and remote.stats["bad_replies"] == 0
        finally:
            remote.close()


def test_plain_infer_only_gives_the_in_process_candidates_by_k_calls_of_its_noise(pixel_policy):
    hist = pixel_hist(b=1)
    with PolicyServer(pixel_policy, methods=("infer",)) as server:
        assert server.metadata[wire.META_METHODS] == ["infer"] and "noise" in server.metadata[wire.META_RNG]
        remote = RemoteChunkPolicy(server.url)
        remote.bind_fields(PIXEL_ENV)
        g_remote, g_local = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
        got = remote.sample(hist, 4, generator=g_remote)
        n = remote.stats["requests"]
        remote.close()
    assert n == 4 and getattr(remote, "guided_sample", None) is None
    # the same noise; K calls of one env round differently from one batch of K (float32, ~1e-6)
    torch.testing.assert_close(got, pixel_policy.sample(hist, 4, generator=g_local), rtol=0, atol=1e-5)
    assert torch.equal(g_remote.get_state(), g_local.get_state())


def test_a_server_asking_for_224_images_gets_them_resized(pixel_policy):
    hist = pixel_hist(b=1)
    with PolicyServer(pixel_policy, image_size=224) as server:
        assert server.metadata[wire.META_INPUTS]["observation/image"]["shape"] == [224, 224, 3]
        remote = RemoteChunkPolicy(server.url)
        remote.bind_fields(PIXEL_ENV)
        req = remote._obs(hist.numpy())
        out = remote.sample(hist, 2, generator=torch.Generator().manual_seed(0))
        remote.close()
    assert req["observation/image"].shape == (1, 2, 224, 224, 3)
    assert out.shape == (1, 2, 16, 2) and torch.isfinite(out).all() and remote.stats["bad_replies"] == 0
    with pytest.raises(ValueError, match="`image_size` needs a pixel policy"):
        PolicyServer(ScriptedPolicy(chunk_size=4, n_action_steps=2), image_size=224)


# ---------------------------------------------------------------------- bad replies: counted faults
@pytest.mark.parametrize(
    "bad, what",
    [
        (lambda a: a[..., :-1, :], "shape"),  # wrong horizon
        (lambda a: a[..., :1], "shape"),  # wrong action size
        (lambda a: a.astype(np.float64), "dtype float64"),  # wrong dtype
        (lambda a: np.full_like(a, np.nan), "non-finite"),  # NaN
    ],
)
def test_a_bad_reply_is_a_counted_fault_and_the_stack_falls_back(bad, what, caplog):
    from eve_gym.testing import FakeChunkEnv
    from eve_gym.wrappers import CandidateSampling, ChunkExecution

    async def handler(ws):
        await ws.send(meta())
        async for msg in ws:
            req = wire.unpackb(msg)
            hist = torch.from_numpy(np.array(req[wire.OBS_STATE], np.float32))
            good = SCRIPTED.sample(hist, int(req[wire.NUM_SAMPLES]), generator=torch.Generator()).numpy()
            await ws.send(wire.packb({wire.ACTIONS: bad(good)}))

    with ScriptedServer(handler) as server:
        policy = RemoteChunkPolicy(server.url)
        out = policy.sample(torch.zeros(1, 1, 2), 3, generator=torch.Generator().manual_seed(0))
        assert out.shape == (1, 3, 4, 2) and torch.isnan(out).all()
        env = CandidateSampling(
            ChunkExecution(FakeChunkEnv(), chunk_size=4, n_action_steps=2), policy, num_candidates=3
        )
        _, info = env.reset(seed=0)
        policy.close()
    cand = info["eve"]["candidates"]
    assert torch.isfinite(cand["chunks"]).all() and int(cand["num_nonfinite"][0]) == 3  # the safe action
    assert policy.stats["bad_replies"] == 2 and policy.stats["server_errors"] == 0
    lines = [r.getMessage() for r in caplog.records if "policy fault" in r.getMessage()]
    assert any(what in line and "\n" not in line for line in lines)


def test_a_guided_reply_without_a_finite_max_abs_runs_the_nominal_chunk():
    async def handler(ws):
        await ws.send(meta())
        async for msg in ws:
            req = wire.unpackb(msg)
            ref = np.array(req[wire.REFERENCE])
            await ws.send(wire.packb({wire.ACTIONS: ref, wire.MAX_ABS: np.zeros(3, np.float32)}))  # (B,) = 1

    with ScriptedServer(handler) as server:
        policy = RemoteChunkPolicy(server.url)
        out = policy.guided_sample(torch.zeros(1, 1, 2), torch.zeros(1, 4, 2), guidance_scale=1.0)
        policy.close()
    assert torch.isnan(out.actions).all() and torch.isnan(out.max_abs).all() and policy.stats["bad_replies"] == 1


# ---------------------------------------------------------------------- eve-eval: refused before any episode
def _eve_eval(url: str, out) -> subprocess.CompletedProcess:
    return subprocess.run(
        [
            sys.executable,
            "-m",
            "eve_gym.cli.eval",
            "--tasks",
            "PutCubeOnPlatePixels-v1",
            "--arms",
            "base",
            "--episodes",
            "1",
            "--policy",
            url,
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=300,
        stdin=subprocess.DEVNULL,
        cwd=REPO,
    )


def _pixel_meta(inputs: dict) -> bytes:
    m = dataclasses.replace(
        SCRIPTED.metadata,
        n_obs_steps=2,
        chunk_size=16,
        n_action_steps=8,
        action_dim=4,
        action_low=(-1.0,) * 4,
        action_high=(1.0,) * 4,
        env_id="PutCubeOnPlatePixels-v1",
    )
    return wire.packb(
        {
            wire.META_PROTOCOL: 1,
            wire.META_SERVER_ID: uuid.uuid4().hex,
            wire.META_METADATA: dataclasses.asdict(m),
            wire.META_METHODS: ["infer"],
            wire.META_INPUTS: inputs,
        }
    )


@pytest.mark.slow
def test_eve_eval_refuses_a_declared_key_the_env_cannot_give_and_a_server_without_metadata(tmp_path):
    async def wrist(ws):
        await ws.send(
            _pixel_meta(
                {
                    "observation/wrist_image": {"type": "image", "shape": [224, 224, 3]},
                    "observation/state": {"type": "state", "shape": [25]},
                }
            )
        )
        async for _ in ws:
            pass

    async def mute(ws):  # accepts the connection and never sends its metadata
        async for _ in ws:
            pass

    with ScriptedServer(wrist) as server:
        proc = _eve_eval(server.url, tmp_path / "wrist")
    assert proc.returncode == 2, proc.stderr[-2000:]
    err = proc.stderr.strip().splitlines()
    assert "'observation/wrist_image': the env has no such camera" in err[-1] and "PutCubeOnPlatePixels-v1" in err[-1]
    with ScriptedServer(mute) as server:
        proc = _eve_eval(server.url + "?connect_timeout_s=1&max_retries=0", tmp_path / "mute")
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "timed out connecting" in proc.stderr.strip().splitlines()[-1]
    assert not (tmp_path / "wrist" / "episodes.jsonl").exists() and not (tmp_path / "mute" / "episodes.jsonl").exists()


@pytest.mark.parametrize("name", ["PutCubeOnPlate-v1-pixel-flow", "PutCubeOnPlate-v1-pixel-diffusion"])
def test_the_shipped_pixel_policies_declare_camera_state_and_prompt_and_equal_in_process(name):
    from eve_gym.policies.factory import load_policy

    policy = load_policy(name)
    lay = policy.layout
    env = EnvFields(lay.dim, lay, "put the red cube on the plate")
    g = torch.Generator().manual_seed(0)
    hist = torch.cat(
        [torch.randn(1, 2, 25, generator=g), torch.randint(0, 256, (1, 2, lay.image_dim), generator=g)], -1
    )
    with PolicyServer(policy, name=name) as server:
        declared = server.metadata[wire.META_INPUTS]
        remote = RemoteChunkPolicy(server.url)
        remote.bind_fields(env)
        got = remote.sample(hist, 4, generator=torch.Generator().manual_seed(1))
        remote.close()
    assert declared == {
        "observation/image": {
            "type": "image",
            "shape": [64, 64, 3],
            "frames": 2,
            "dtype": "uint8",
            "camera": "policy_camera",
        },
        "observation/state": {"type": "state", "shape": [25], "frames": 2, "dtype": "float32"},
        "prompt": {"type": "prompt"},
    }
    torch.testing.assert_close(got, policy.sample(hist, 4, generator=torch.Generator().manual_seed(1)), rtol=0, atol=0)
