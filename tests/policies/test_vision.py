"""Pixel-conditioned chunk policies (eve_gym.policies.vision) on fake data, and the flat pixel obs on a real env."""

from __future__ import annotations

import json

import pytest
import torch

from eve_gym.pixels import PixelLayout
from eve_gym.policies.vision import SpatialSoftmaxEncoder, fit_normalizers, make_pixel_policy, random_shift

LAYOUT = PixelLayout(4, (16, 16, 3))
ENC = {"feature_dim": 16, "channels": 8, "num_keypoints": 4}
SMALL = dict(action_dim=2, action_low=[-1.0, -1.0], action_high=[1.0, 1.0], down_dims=[16, 32], chunk_size=8,
             n_action_steps=4, n_obs_steps=2, num_inference_steps=4, step_embed_dim=16, n_groups=4)


def _scene(left: torch.Tensor) -> torch.Tensor:
    """(N, O, D) flat pixel obs: a white square on the left (left=True) or right of a black image."""
    n = left.shape[0]
    img = torch.zeros(n, 16, 16, 3)
    img[left, 4:12, 1:6] = 255.0
    img[~left, 4:12, 10:15] = 255.0
    flat = torch.cat([torch.zeros(n, LAYOUT.proprio_dim), img.reshape(n, -1)], 1)
    return flat[:, None].repeat(1, 2, 1)


def test_spatial_softmax_features_follow_where_the_content_is():
    torch.manual_seed(0)
    enc = SpatialSoftmaxEncoder(**ENC)
    left, right = LAYOUT.split(_scene(torch.tensor([True, False]))[:, 0])[1]
    with torch.no_grad():
        f = enc(torch.stack([left, right]))
    assert f.shape == (2, 16) and float((f[0] - f[1]).abs().max()) > 1e-3


def test_random_shift_moves_each_windows_frames_together_and_keeps_the_proprioception():
    lay = PixelLayout(3, (8, 8, 3))
    b, o = 16, 2
    img = torch.zeros(b, o, 8, 8, 3)
    img[:, :, 3, 4, :] = 255.0  # one bright pixel at row 3, column 4 in every frame
    img[:, 1, 0, 0, 1] = 7.0  # a mark that only the second frame carries (the frames differ)
    proprio = torch.arange(b * o * 3, dtype=torch.float32).reshape(b, o, 3)
    obs = torch.cat([proprio, img.reshape(b, o, -1)], -1)
    out = random_shift(obs, lay, 2, torch.Generator().manual_seed(0))
    assert out.shape == obs.shape and torch.equal(out[..., :3], proprio)
    shifted = out[..., 3:].reshape(b, o, 8, 8, 3)
    moves = set()
    for i in range(b):
        where = [tuple(torch.nonzero(shifted[i, t, :, :, 0] == 255.0)[0].tolist()) for t in range(o)]
        assert where[0] == where[1]  # the same offset for both frames of a window
        dy, dx = where[0][0] - 3, where[0][1] - 4
        assert -2 <= dy <= 2 and -2 <= dx <= 2 and float(shifted[i, 0].sum()) == 255.0 * 3
        moves.add((dy, dx))
    assert len(moves) > 4  # offsets differ between windows
    again = random_shift(obs, lay, 2, torch.Generator().manual_seed(0))
    assert torch.equal(out, again)  # seeded by the generator
    assert random_shift(obs, lay, 0) is obs
    with pytest.raises(ValueError, match="windows"):
        random_shift(obs[0], lay, 2)


@pytest.mark.parametrize("policy_type", ["diffusion", "flow_matching"])
def test_pixel_policy_learns_an_image_only_rule_and_round_trips_through_load_policy(policy_type, tmp_path):
    import eve_gym

    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    left = torch.rand(256, generator=g) < 0.5
    obs = _scene(left)
    actions = torch.zeros(256, 8, 2)
    actions[:, :, 0] = torch.where(left, 0.8, -0.8)[:, None]  # the action is read off the image only
    data = type("D", (), {"obs": obs, "actions": actions})
    obs_n, act_n = fit_normalizers(data, LAYOUT)
    policy = make_pixel_policy(LAYOUT, policy_type=policy_type, encoder=ENC, obs_normalizer=obs_n,
                               action_normalizer=act_n, **SMALL)
    opt = torch.optim.AdamW(policy.parameters(), lr=3e-3)
    policy.train()
    for _ in range(120):
        idx = torch.randint(0, 256, (64,), generator=g)
        loss = policy.compute_loss(obs[idx], actions[idx], generator=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
    policy.eval()
    test = _scene(torch.tensor([True, False]))
    chunks = policy.sample(test, 8, generator=torch.Generator().manual_seed(1))
    assert tuple(chunks.shape) == (2, 8, 8, 2)
    mean_x = chunks[..., 0].mean(dim=(1, 2))
    assert float(mean_x[0]) > 0.3 and float(mean_x[1]) < -0.3, mean_x  # left image -> +x, right -> -x
    guided = policy.guided_sample(test, torch.zeros(2, 8, 2), guidance_scale=0.0,
                                  noise=torch.randn(2, 8, 2, generator=torch.Generator().manual_seed(2)))
    plain = policy.sample(test, 1, noise=torch.randn(2, 1, 8, 2, generator=torch.Generator().manual_seed(2)))
    torch.testing.assert_close(guided.actions, plain[:, 0])  # guidance 0 is the unguided path
    policy.save_pretrained(tmp_path / "ckpt")
    loaded = eve_gym.load_policy(str(tmp_path / "ckpt"))
    assert type(loaded) is type(policy) and loaded.layout == LAYOUT
    again = loaded.sample(test, 8, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(again, chunks)


def test_init_image_encoder_copies_a_checkpoints_encoder_and_refuses_another_layout_or_size(tmp_path):
    """``eve-train --init-encoder``: the image encoder starts from another pixel checkpoint's (e.g. the flow variant's
    for a diffusion one) and nothing else does; another camera layout or encoder size is refused by name."""
    from eve_gym.training.config import TrainConfig, check_encoder_options
    from eve_gym.training.train import init_image_encoder

    torch.manual_seed(0)
    source = make_pixel_policy(LAYOUT, policy_type="flow_matching", encoder=ENC, **SMALL)
    source.save_pretrained(tmp_path / "flow")
    torch.manual_seed(1)
    target = make_pixel_policy(LAYOUT, policy_type="diffusion", encoder=ENC, **SMALL)
    net_before = {k: v.clone() for k, v in target.net.state_dict().items()}
    assert any(not torch.equal(a, b) for a, b in zip(target.image_encoder.state_dict().values(),
                                                      source.image_encoder.state_dict().values()))
    init_image_encoder(target, tmp_path / "flow")
    for (k, a), b in zip(target.image_encoder.state_dict().items(), source.image_encoder.state_dict().values()):
        assert torch.equal(a, b), k
    assert all(torch.equal(v, net_before[k]) for k, v in target.net.state_dict().items())  # the denoiser is its own
    other_layout = make_pixel_policy(PixelLayout(4, (8, 8, 3)), encoder=ENC, **SMALL)
    with pytest.raises(ValueError, match="sees"):
        init_image_encoder(other_layout, tmp_path / "flow")
    wider = make_pixel_policy(LAYOUT, encoder={**ENC, "channels": 4}, **SMALL)
    with pytest.raises(ValueError, match="has encoder"):
        init_image_encoder(wider, tmp_path / "flow")
    # settings that cannot apply are refused before any work
    with pytest.raises(ValueError, match="needs `init_encoder`"):
        check_encoder_options(TrainConfig(obs_mode="rgb", freeze_encoder=True))
    with pytest.raises(ValueError, match="obs_mode is 'state'"):
        check_encoder_options(TrainConfig(init_encoder=str(tmp_path / "flow")))
    with pytest.raises(ValueError, match="no vision.json"):
        check_encoder_options(TrainConfig(obs_mode="rgb", init_encoder=str(tmp_path)))
    check_encoder_options(TrainConfig(obs_mode="rgb", init_encoder=str(tmp_path / "flow"), freeze_encoder=True))


def test_eve_train_refuses_settings_that_cannot_train_in_one_line_before_writing_anything(tmp_path):
    from eve_gym.cli.train import main

    frozen_random = ["--env-id", "PutCubeOnPlate-v1", "--obs-mode", "rgb", "--freeze-encoder"]
    for argv, match in ((frozen_random, "needs `init_encoder`"),
                        (["--env-id", "PickCube-v1", "--obs-mode", "rgb"], "SimplerEnv-style tasks")):
        with pytest.raises(SystemExit, match=f"^eve-train: error: .*{match}"):
            main([*argv, "--out", str(tmp_path / "run")])
    assert not (tmp_path / "run").exists()


def test_card_readme_writes_the_inference_and_encoder_lines_only_when_the_card_has_them():
    """One README format for eve-train's card and eve-train recard's re-evaluated one."""
    from eve_gym.training.train import card_readme

    card = {"policy_type": "diffusion", "env_id": "PutCubeOnPlate-v1", "control_mode": "pd_ee_delta_pos",
            "train_config": {"batch_size": 64, "demos_dir": "d", "num_threads": 1, "init_encoder": None},
            "eval": {"episodes": 100, "seed": 1000, "max_episode_steps": 100, "successes": 61,
                     "wilson95": [0.51, 0.70]},
            "iterations": 8000, "best_iteration": 6000, "num_demos": 600, "seed": 0, "wall_time_s": 1500.0,
            "torch_threads": 1, "replan_s_k40": 0.1234, "command": "eve-train --x"}
    text = card_readme(card)
    assert text.startswith("# diffusion policy for PutCubeOnPlate-v1 (pd_ee_delta_pos)\n\n")
    assert "- success: 61/100 = 0.61 (Wilson 95% [0.51, 0.70]), seeds 1000..1099, horizon 100 steps\n" in text
    assert "batch 64, 600 demos (d), seed 0, wall 25.0 min" in text and "0.123 s per replan" in text
    assert "inference:" not in text and "image encoder" not in text
    card["train_config"].update(init_encoder="ckpt/flow", freeze_encoder=True)
    card["inference"] = {"scheduler": "ddpm", "num_inference_steps": 100, "threads": 1, "command": "recard x",
                         "before": {"scheduler": "ddim", "num_inference_steps": 10},
                         "eval_before": {"successes": 3, "episodes": 100}}
    text = card_readme(card)
    assert ("- inference: ddpm, 100 steps (trained with ddim, 10 steps at its periodic evaluations, then 3/100 on "
            "these seeds); set by `recard x`\n") in text
    assert "- image encoder started from `ckpt/flow` and kept fixed (only the denoiser trained)\n" in text


def test_bad_pixel_observations_are_refused_with_the_sizes_named():
    policy = make_pixel_policy(LAYOUT, encoder=ENC, **SMALL)
    with pytest.raises(ValueError, match=r"must have 772 entries"):
        policy.sample(torch.zeros(1, 2, 42), 2)


@pytest.mark.sim
@pytest.mark.slow
def test_a_pixel_policy_runs_in_the_eval_runner_on_a_pixels_task_with_a_visual_variant(tmp_path):
    from eve_gym.eval.config import EvalConfig
    from eve_gym.eval.presets import ARMS
    from eve_gym.eval.runner import ArmRuntime, run_episode
    from eve_gym.runs import validate_record
    from eve_gym.tasks.simpler_scene import PIXEL_IDS

    torch.manual_seed(0)
    lay = PixelLayout(25, (64, 64, 3))
    policy = make_pixel_policy(lay, encoder=ENC, env_id=PIXEL_IDS[0], **{**SMALL, "action_dim": 4,
                               "action_low": [-1.0] * 4, "action_high": [1.0] * 4})
    policy.save_pretrained(tmp_path / "pix")
    name = f"{PIXEL_IDS[0]}@light1"
    cfg = EvalConfig(tasks=(name,), arms=(ARMS["always"],), episodes=1, num_candidates=4, audit=False,
                     policy=str(tmp_path / "pix"), max_episode_steps=12)
    rt = ArmRuntime(name, ARMS["always"], cfg, None)
    try:
        assert tuple(rt.env.reset(seed=0)[0].shape) == (1, lay.dim)
        rec = run_episode(rt, 0)
    finally:
        rt.close()
    assert rec["error"] is None, rec["error"]
    validate_record(rec)
    assert rec["length"] == 12 and rec["verifier_calls"] > 0  # the oracle verifiers steered it


@pytest.mark.sim
def test_flat_pixel_obs_carries_the_policy_camera_through_chunk_execution():
    from eve_gym.envs import make_env
    from eve_gym.policies.vision import FlatPixelObs
    from eve_gym.wrappers.chunk_execution import ChunkExecution

    raw = make_env("PutCubeOnPlate-v1", obs_mode="rgb", control_mode="pd_ee_delta_pos", max_episode_steps=160)
    env = FlatPixelObs(raw)
    try:
        lay = env.layout
        assert lay.proprio_dim == 25 and lay.image_shape == (64, 64, 3)
        ref, _ = raw.reset(seed=0)
        chunked = ChunkExecution(env, chunk_size=4, n_action_steps=2, n_obs_steps=2)
        obs, _ = chunked.reset(seed=0)
        assert tuple(chunked.obs_history.shape) == (1, 2, lay.dim)
        proprio, img = lay.split(obs)
        torch.testing.assert_close(img[0].movedim(0, -1) * 255.0, ref["sensor_data"]["policy_camera"]["rgb"][0].float())
        torch.testing.assert_close(proprio[0, :9], ref["agent"]["qpos"][0].float())
        chunked.step(torch.zeros(1, 4, 4))
        assert tuple(chunked.obs_history.shape) == (1, 2, lay.dim)
        pixels = make_env("PutCubeOnPlatePixels-v1", control_mode="pd_ee_delta_pos", max_episode_steps=160)
        try:  # the ...Pixels-v1 id observes the same vector without the wrapper
            torch.testing.assert_close(pixels.reset(seed=0)[0], env.reset(seed=0)[0])
        finally:
            pixels.close()
    finally:
        env.close()


@pytest.mark.sim
def test_eve_train_trains_a_pixel_policy_on_rgb_demos_and_writes_a_pixel_card(tmp_path):
    """``eve-train --obs-mode rgb``: rgb demos of a SimplerEnv-style task in, a pixel checkpoint out (vision.json,
    the encoder's weights trained, not only the denoiser's), evaluated on the task's flat-pixel id."""
    from eve_gym.policies.factory import load_policy
    from eve_gym.tasks.simpler_scene import SIMPLER_IDS, pixel_id
    from eve_gym.training.demos import demo_files, generate_demos
    from eve_gym.training.train import TrainConfig, train

    env_id = SIMPLER_IDS[0]
    generate_demos(env_id, 2, ["pd_ee_delta_pos"], tmp_path / "demos", obs_mode="rgb")
    assert demo_files(tmp_path / "demos", env_id, "pd_ee_delta_pos", obs_mode="rgb")
    assert not demo_files(tmp_path / "demos", env_id, "pd_ee_delta_pos")  # the state glob does not take rgb files
    cfg = TrainConfig(env_id=env_id, obs_mode="rgb", demos_dir=str(tmp_path / "demos"), iterations=4, batch_size=8,
                      warmup_steps=1, down_dims=[8, 16], encoder_channels=4, eval_every=4, eval_episodes=1,
                      final_eval_episodes=1, max_episode_steps=8, num_threads=1, out=str(tmp_path / "run"))
    best = train(cfg)
    assert (best / "vision.json").is_file()
    policy = load_policy(str(best))
    assert policy.config.env_id == pixel_id(env_id) and hasattr(policy, "image_encoder")
    card = json.loads((best / "card.json").read_text())
    assert card["eval"]["episodes"] == 1 and card["num_params"] > sum(p.numel() for p in policy.net.parameters())
    assert card["replan_s_k40"] > 0 and card["train_config"]["image_shift"] == 4  # the card says what sampling costs
    assert "s per replan of 40 candidates" in (best / "README.md").read_text()
    # the encoder was trained (optimiser and EMA follow it): its weights left those it starts from with this seed
    from eve_gym.training.dataset import load_pixel_demos
    from eve_gym.training.train import _build, _env_facts

    facts = _env_facts(cfg)
    data, layout = load_pixel_demos(demo_files(cfg.demos_dir, env_id, cfg.control_mode, obs_mode="rgb"),
                                    n_obs_steps=cfg.n_obs_steps, chunk_size=cfg.chunk_size)
    torch.manual_seed(cfg.seed)
    start = _build(cfg, facts, data, layout)
    assert any(not torch.equal(a, b) for a, b in zip(policy.image_encoder.state_dict().values(),
                                                      start.image_encoder.state_dict().values()))
    # a diffusion run whose encoder starts from this checkpoint's and stays fixed: the denoiser alone is trained
    import dataclasses

    frozen = train(dataclasses.replace(cfg, iterations=2, eval_every=2, init_encoder=str(best), freeze_encoder=True,
                                       out=str(tmp_path / "frozen")))
    second = load_policy(str(frozen))
    for a, b in zip(second.image_encoder.state_dict().values(), policy.image_encoder.state_dict().values()):
        assert torch.equal(a, b)
    assert "kept fixed (only the denoiser trained)" in (frozen / "README.md").read_text()
