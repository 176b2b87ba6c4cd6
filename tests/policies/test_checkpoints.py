"""Tests for checkpoint I/O: save/load round trips, CheckpointError messages, and shipped checkpoints."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from eve_gym.ops.incorporation import masked_rms
from eve_gym.policies import factory
from eve_gym.policies.diffusion.modeling_diffusion import DiffusionPolicy
from eve_gym.policies.flow_matching.modeling_flow_matching import FlowMatchingPolicy
from eve_gym.policies.modeling import CheckpointError, GenerativeChunkPolicy
from eve_gym.policies.normalize import MinMaxNormalizer
from tests.helpers import tiny_policy

D_RAW, A = 6, 2
SHIPPED = factory.available_checkpoints()  # collected once, so the parametrized ids are the names
#: the shipped diffusion / flow-matching checkpoints (an SB3 checkpoint has its own tests)
GENERATIVE = [n for n in SHIPPED if json.loads((factory.CHECKPOINT_DIR / n / "config.json").read_text())
              .get("policy_type") in ("diffusion", "flow_matching")]




def make_policy(policy_type: str = "diffusion") -> GenerativeChunkPolicy:
    """A tiny policy with non-trivial normalisers and a kept subset of the observation."""
    obs_n = MinMaxNormalizer(torch.tensor([-2.0, -1.0, 0.0, 0.5]), torch.tensor([2.0, 3.0, 1.0, 0.6]))
    act_n = MinMaxNormalizer(torch.tensor([-0.8, -0.3]), torch.tensor([0.6, 0.4]))
    return tiny_policy(policy_type, obs_dim=D_RAW, action_dim=A, normalizers=(obs_n, act_n), obs_keep=[0, 2, 3, 5],
                       action_low=[-1.0, -0.5], action_high=[1.0, 0.5], num_inference_steps=4)


@pytest.fixture
def saved(tmp_path: Path) -> Path:
    folder = tmp_path / "ckpt"
    make_policy().save_pretrained(folder)
    return folder


def _edit_config(folder: Path, **changes) -> None:
    path = folder / "config.json"
    data = json.loads(path.read_text())
    data.update(changes)
    path.write_text(json.dumps(data))


# --------------------------------------------------------------------------------------------
# round trip
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("policy_type", ["diffusion", "flow_matching"])
def test_save_load_round_trip_samples_bitwise(tmp_path, policy_type):
    policy = make_policy(policy_type)
    policy.save_pretrained(tmp_path / "p")
    assert sorted(p.name for p in (tmp_path / "p").iterdir()) == ["config.json", "model.safetensors"]
    loaded = GenerativeChunkPolicy.from_pretrained(tmp_path / "p")
    assert type(loaded) is type(policy)
    assert loaded.config == policy.config and loaded.metadata == policy.metadata
    assert not loaded.training
    assert loaded.card == {} and loaded.checkpoint_dir == str(tmp_path / "p")
    obs = torch.randn(2, 2, D_RAW, generator=torch.Generator().manual_seed(1))
    g1, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    assert torch.equal(policy.sample(obs, 3, generator=g1), loaded.sample(obs, 3, generator=g2))
    z = torch.zeros(2, 16, A)
    assert torch.equal(
        policy.guided_sample(obs, z, guidance_scale=2.0, generator=torch.Generator().manual_seed(4)).actions,
        loaded.guided_sample(obs, z, guidance_scale=2.0, generator=torch.Generator().manual_seed(4)).actions,
    )


def test_round_trip_restores_normalizers(saved):
    loaded = GenerativeChunkPolicy.from_pretrained(saved)
    torch.testing.assert_close(loaded.action_normalizer.low, torch.tensor([-0.8, -0.3]))
    torch.testing.assert_close(loaded.obs_normalizer.high, torch.tensor([2.0, 3.0, 1.0, 0.6]))
    assert loaded.obs_keep.tolist() == [0, 2, 3, 5]


def test_from_pretrained_reads_card_and_subclass(saved):
    (saved / "card.json").write_text(json.dumps({"seed": 0, "eval": {"success_rate": 0.5}}))
    loaded = DiffusionPolicy.from_pretrained(saved)
    assert loaded.card["eval"]["success_rate"] == 0.5


def test_load_policy_by_path(saved):
    assert isinstance(factory.load_policy(str(saved)), DiffusionPolicy)


# --------------------------------------------------------------------------------------------
# CheckpointError
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["config.json", "model.safetensors"])
def test_missing_file_names_it(saved, name):
    (saved / name).unlink()
    with pytest.raises(CheckpointError, match=f"is missing {name}"):
        GenerativeChunkPolicy.from_pretrained(saved)


def test_unknown_config_field_names_it(saved):
    _edit_config(saved, bogus_field=1)
    with pytest.raises(
        CheckpointError, match=r"config\.json: unknown policy config fields: \['bogus_field'\]"
    ):
        GenerativeChunkPolicy.from_pretrained(saved)


def test_wrong_shapes_name_the_mismatch(saved):
    _edit_config(saved, down_dims=[16, 32])
    with pytest.raises(
        CheckpointError,
        match=r"does not match config\.json: shape mismatch .*file \(8, 2, 5\) "
        r"vs config \(16, 2, 5\)",
    ):
        GenerativeChunkPolicy.from_pretrained(saved)


def test_extra_level_names_missing_keys(saved):
    _edit_config(saved, down_dims=[8, 16, 32])
    with pytest.raises(CheckpointError, match=r"does not match config\.json: missing \["):
        GenerativeChunkPolicy.from_pretrained(saved)


@pytest.mark.parametrize(
    ("content", "match"),
    [
        ("{not json", "is not valid JSON"),
        (json.dumps({"chunk_size": 0}), "`chunk_size` must be >= 1, got 0"),
        (json.dumps({"policy_type": "gan"}), "`policy_type` must be 'diffusion' or 'flow_matching'"),
    ],
)
def test_bad_config_content(saved, content, match):
    (saved / "config.json").write_text(content)
    with pytest.raises(CheckpointError, match=match):
        GenerativeChunkPolicy.from_pretrained(saved)


def test_unreadable_weights(saved):
    (saved / "model.safetensors").write_bytes(b"\x00\x01 not a safetensors file")
    with pytest.raises(CheckpointError, match="model.safetensors is unreadable"):
        GenerativeChunkPolicy.from_pretrained(saved)


def test_wrong_subclass(saved):
    with pytest.raises(CheckpointError, match="holds a diffusion policy, not FlowMatchingPolicy"):
        FlowMatchingPolicy.from_pretrained(saved)


def test_load_policy_unknown_name():
    with pytest.raises(CheckpointError, match="no checkpoint 'NoSuchTask-v0-diffusion'"):
        factory.load_policy("NoSuchTask-v0-diffusion")


# --------------------------------------------------------------------------------------------
# shipped checkpoints (eve_gym/checkpoints/*/)
# --------------------------------------------------------------------------------------------

# The checkpoints the README's table and the task defaults name; `make test` (and CI) fails when one
# does not ship (no silent pass on an empty folder).
EXPECTED = ["FetchOpen-v1-flow", "FetchPick-v1-flow", "PickCube-v1-diffusion", "PickCube-v1-flow",
            "PushCube-v1-diffusion", "PushCube-v1-flow", "PutCubeOnPlate-v1-pixel-diffusion",
            "PutCubeOnPlate-v1-pixel-flow", "StackCube-v1-diffusion"]


def test_shipped_checkpoints_are_the_documented_ones():
    assert set(EXPECTED) <= set(GENERATIVE), f"missing: {sorted(set(EXPECTED) - set(GENERATIVE))}"
    assert set(factory.DEFAULTS.values()) <= set(SHIPPED)
    for name in EXPECTED:
        folder = factory.CHECKPOINT_DIR / name
        weights = folder / "model.safetensors"
        assert weights.stat().st_size > 100_000, f"{weights} is not a real checkpoint (Git LFS pointer?)"
        assert (folder / "card.json").is_file() and (folder / "README.md").is_file()


@pytest.mark.parametrize("name", GENERATIVE)
def test_shipped_checkpoint_loads_and_samples(name):
    policy = factory.load_policy(name)
    folder = factory.CHECKPOINT_DIR / name
    assert (folder / "card.json").is_file(), (
        f"{folder} has no card.json (training command, seeds, success)"
    )
    meta = policy.metadata
    assert meta.env_id == policy.config.env_id and meta.action_dim == len(meta.action_low)
    obs = torch.zeros(1, meta.n_obs_steps, policy.config.obs_dim_raw)
    out = policy.sample(obs, 2, generator=torch.Generator().manual_seed(0))
    assert out.shape == (1, 2, meta.chunk_size, meta.action_dim) and torch.isfinite(out).all()


@pytest.mark.parametrize("name", GENERATIVE)
@pytest.mark.parametrize("guidance_steps", [6, None])
def test_shipped_checkpoint_guidance_converges_up_to_five(name, guidance_steps):
    """The stable range pinned on random weights (test_diffusion.py) holds for the trained model.

    Measured on PickCube-v1-diffusion (4 in-range observations, z = nominal + 0.3): distance 0.31
    unguided, 0.20 / 0.14 / 0.070 at w = 1 / 2 / 5 over the last 6 steps; w = 10 is worse again
    (0.27 last 6, 18 over all 10 steps: diverged).
    """
    policy = factory.load_policy(name)
    cfg, norm = policy.config, policy.obs_normalizer
    obs = torch.zeros(4, cfg.n_obs_steps, cfg.obs_dim_raw)
    u = torch.rand(4, 1, len(policy.obs_keep), generator=torch.Generator().manual_seed(0))
    obs[..., policy.obs_keep] = norm.low + (norm.high - norm.low) * u  # inside the training range
    nominal = policy.sample(obs, 1, generator=torch.Generator().manual_seed(0))[:, 0]
    # the reference stays inside the demos' action range (a verifier's answer does: a candidate, or a nudge of the
    # arm rows); on FetchPick-v1-flow the head and torso rows span +-0.025 in the demos, and +0.3 there (12 of their
    # ranges off) made w = 1, 2 move samples away (0.310 -> 0.316, 0.325), w = 5 toward (0.241)
    lo = torch.maximum(torch.tensor(cfg.action_low), policy.action_normalizer.low)
    hi = torch.minimum(torch.tensor(cfg.action_high), policy.action_normalizer.high)
    z = torch.clamp(nominal + 0.3, lo, hi)
    noise = torch.randn(4, cfg.chunk_size, cfg.action_dim, generator=torch.Generator().manual_seed(1))
    dists = [
        masked_rms(policy.guided_sample(obs, z, guidance_scale=w, guidance_steps=guidance_steps,
                                        noise=noise).actions, z)
        .mean()
        .item()
        for w in (0.0, 1.0, 2.0, 5.0)
    ]
    assert all(b < a for a, b in zip(dists, dists[1:])), dists


@pytest.mark.sim
@pytest.mark.parametrize("name", GENERATIVE)
def test_shipped_checkpoint_rollout(name):
    from eve_gym.training.rollout import evaluate_policy

    policy = factory.load_policy(name)
    res = evaluate_policy(policy, policy.metadata.env_id, num_episodes=1, seed=0, max_episode_steps=16)
    again = evaluate_policy(policy, policy.metadata.env_id, num_episodes=1, seed=0, max_episode_steps=16)
    assert res["num_episodes"] == 1 and res["lengths"] == [16]  # no policy picks the cube in 16 steps
    assert res == again  # seeded: the same episode replays exactly


@pytest.mark.sim
def test_card_with_a_perfect_score_succeeds_on_its_evaluation_seeds():
    """PickCube-v1-flow's card says 100/100 on seeds 1000..1099: its first two seeds must succeed."""
    from eve_gym.training.rollout import evaluate_policy

    card = json.loads((factory.CHECKPOINT_DIR / "PickCube-v1-flow" / "card.json").read_text())["eval"]
    assert (card["successes"], card["episodes"], card["seed"]) == (100, 100, 1000)
    policy = factory.load_policy("PickCube-v1-flow")
    res = evaluate_policy(policy, "PickCube-v1", num_episodes=2, seed=card["seed"],
                          max_episode_steps=card["max_episode_steps"])
    assert res["success_once"] == [True, True], res


def test_the_base_class_loads_registered_types_only_and_load_policy_registers_them():
    """modeling.py imports no subclass (no cycle): a fresh process that imported none gets a CheckpointError
    naming the fix, and load_policy registers both classes first."""
    import subprocess
    import sys

    code = ("from eve_gym.policies.modeling import CheckpointError, GenerativeChunkPolicy\n"
            "from eve_gym.policies.factory import CHECKPOINT_DIR, load_policy\n"
            "try:\n"
            "    GenerativeChunkPolicy.from_pretrained(CHECKPOINT_DIR / 'PickCube-v1-flow')\n"
            "except CheckpointError as e:\n"
            "    print('error:', e)\n"
            "print(type(load_policy('PickCube-v1-flow')).__name__)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert "error: unknown policy_type 'flow_matching'; known: []" in out and "load_policy" in out
    assert out.strip().endswith("FlowMatchingPolicy")


@pytest.mark.sim
@pytest.mark.parametrize("env_id, successes", [("FetchPick-v1", 98), ("FetchOpen-v1", 97)])
def test_fetch_joint_space_card_holds_on_its_first_evaluation_seeds(env_id, successes):
    """FetchPick-v1-flow's card says 98/100 and FetchOpen-v1-flow's 97/100 on seeds 1000..1099 (horizon 200): the
    first two seeds succeed, through the 13-D joint-space controller, with the checkpoint's gripper row (7) from the
    controller layout."""
    from eve_gym.training.rollout import evaluate_policy

    name = factory.default_checkpoint(env_id)
    card = json.loads((factory.CHECKPOINT_DIR / name / "card.json").read_text())["eval"]
    assert (card["successes"], card["episodes"], card["seed"]) == (successes, 100, 1000)
    policy = factory.load_policy(name)
    assert policy.metadata.control_mode == "pd_joint_delta_pos" and policy.config.gripper_index == 7
    res = evaluate_policy(policy, env_id, num_episodes=2, seed=card["seed"],
                          max_episode_steps=card["max_episode_steps"])
    assert res["success_once"] == [True, True], res


@pytest.mark.sim
@pytest.mark.parametrize(("name", "successes"), [("PutCubeOnPlate-v1-pixel-flow", 86),
                                                 ("PutCubeOnPlate-v1-pixel-diffusion", 94)])
def test_pixel_policy_card_holds_on_its_first_evaluation_seeds(name, successes):
    """The pixel policies (flow: 86/100 on seeds 1000..1099, the default of PutCubeOnPlatePixels-v1; diffusion: 94/100,
    its image encoder started from the flow policy's): policies that see only the 64 x 64 policy camera and
    proprioception, whose first two card seeds succeed, with the card's training cost and per-replan sampling time."""
    from eve_gym.training.rollout import evaluate_policy

    if name.endswith("flow"):
        assert factory.default_checkpoint("PutCubeOnPlatePixels-v1") == name
    folder = factory.CHECKPOINT_DIR / name
    card = json.loads((folder / "card.json").read_text())
    assert (card["eval"]["successes"], card["eval"]["episodes"], card["eval"]["seed"]) == (successes, 100, 1000)
    assert card["replan_s_k40"] > 0 and card["wall_time_s"] > 0 and card["train_config"]["obs_mode"] == "rgb"
    assert (folder / "vision.json").is_file()
    policy = factory.load_policy(name)
    assert policy.config.policy_type == card["policy_type"] and name.endswith(
        {"flow_matching": "flow", "diffusion": "diffusion"}[card["policy_type"]])
    assert hasattr(policy, "image_encoder") and policy.layout.image_shape == (64, 64, 3)
    res = evaluate_policy(policy, "PutCubeOnPlatePixels-v1", num_episodes=2, seed=card["eval"]["seed"],
                          max_episode_steps=card["eval"]["max_episode_steps"])
    assert res["success_once"] == [True, True], res
