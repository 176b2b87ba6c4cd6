"""``eve-train``: train a diffusion or flow-matching chunk policy on ManiSkill3 demos.

AdamW + cosine schedule with warm-up, EMA weights (power 0.75), periodic closed-loop success
evaluation of the EMA model, seeded, resumable from ``<out>/resume.pt`` (a run may outlive one
working session: rerun the same command). Writes ``<out>/best/`` (config.json, model.safetensors,
card.json, README.md), the checkpoint with the best periodic success, evaluated at the end on
``final_eval_episodes`` held-out seeds with a Wilson 95% interval.
"""
from __future__ import annotations

import dataclasses
import json
import logging
import shlex
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import torch

__all__ = ["TrainConfig", "train", "main"]

logger = logging.getLogger(__name__)


@dataclass
class TrainConfig:
    """Training run settings (every field is a CLI flag)."""

    env_id: str = "PickCube-v1"
    """ManiSkill task to train on."""
    control_mode: str = "pd_ee_delta_pos"
    """Controller of the demos and of the policy (pd_ee_delta_pos trains far better than delta_pose here)."""
    policy_type: Literal["diffusion", "flow_matching"] = "diffusion"
    demos_dir: str = "demos"
    """Where eve-demos wrote the converted demos."""
    num_demos: int | None = None
    """Use at most this many demos (None = all)."""
    iterations: int = 6000
    batch_size: int = 256
    lr: float = 1e-4
    weight_decay: float = 1e-6
    warmup_steps: int = 500
    ema_power: float = 0.75
    down_dims: list[int] = field(default_factory=lambda: [32, 64, 128])
    n_obs_steps: int = 2
    chunk_size: int = 16
    n_action_steps: int = 8
    num_inference_steps: int = 10
    drop_qvel: bool = True
    """Drop joint velocities from the observation (34% vs 60% success at 2.5k iterations in a pilot)."""
    max_episode_steps: int = 150
    """Evaluation horizon (registered limits are shorter than the demos)."""
    eval_every: int = 1000
    eval_episodes: int = 20
    eval_seed: int = 10_000
    final_eval_episodes: int = 100
    final_eval_seed: int = 1000
    seed: int = 0
    num_threads: int = 2
    out: str = "runs/train/PickCube-v1-diffusion"


def _env_facts(cfg: TrainConfig) -> dict:
    from eve_gym.envs import make_env, state_layout

    env = make_env(cfg.env_id, control_mode=cfg.control_mode, render_mode=None)
    env.reset(seed=0)
    layout = state_layout(env)
    space = env.unwrapped.single_action_space
    raw_dim = sum(s.stop - s.start for s in layout.values())
    env.close()
    drop = set(range(layout["agent/qvel"].start, layout["agent/qvel"].stop)) if cfg.drop_qvel else set()
    grasp = layout.get("extra/is_grasped")
    return {"obs_dim_raw": raw_dim, "obs_keep": [i for i in range(raw_dim) if i not in drop],
            "is_grasped_index": grasp.start if grasp else None,
            "action_low": [float(x) for x in space.low], "action_high": [float(x) for x in space.high]}


def _build(cfg: TrainConfig, facts: dict, data):
    from eve_gym.policies.configuration import PolicyConfig
    from eve_gym.policies.modeling import _policy_class
    from eve_gym.policies.normalize import MinMaxNormalizer

    pcfg = PolicyConfig(policy_type=cfg.policy_type, env_id=cfg.env_id, control_mode=cfg.control_mode,
                        obs_dim_raw=facts["obs_dim_raw"], obs_keep=facts["obs_keep"],
                        action_dim=len(facts["action_low"]), action_low=facts["action_low"],
                        action_high=facts["action_high"], n_obs_steps=cfg.n_obs_steps,
                        chunk_size=cfg.chunk_size, n_action_steps=cfg.n_action_steps,
                        down_dims=list(cfg.down_dims), num_inference_steps=cfg.num_inference_steps,
                        gripper_index=-1)
    keep = torch.tensor(pcfg.obs_keep)
    obs_n = MinMaxNormalizer.fit(data.obs[:, -1][:, keep], min_range=pcfg.obs_min_range)
    act_n = MinMaxNormalizer.fit(data.actions.reshape(-1, pcfg.action_dim), min_range=pcfg.action_min_range)
    return _policy_class(cfg.policy_type)(pcfg, obs_n, act_n)


def train(cfg: TrainConfig) -> Path:
    """Runs (or resumes) training; returns the ``best/`` checkpoint folder."""
    from diffusers.optimization import get_cosine_schedule_with_warmup
    from diffusers.training_utils import EMAModel
    from tqdm import tqdm

    from eve_gym.policies.dataset import load_demos
    from eve_gym.policies.demos import demo_files
    from eve_gym.policies.rollout import evaluate_policy

    torch.set_num_threads(cfg.num_threads)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "train_config.json").write_text(json.dumps(dataclasses.asdict(cfg), indent=2))
    files = demo_files(cfg.demos_dir, cfg.env_id, cfg.control_mode)
    if not files:
        raise FileNotFoundError(f"no demos for {cfg.env_id} / {cfg.control_mode} under {cfg.demos_dir}: "
                                f"run `eve-demos --env {cfg.env_id} --control-mode {cfg.control_mode}`")
    facts = _env_facts(cfg)
    data = load_demos(files, n_obs_steps=cfg.n_obs_steps, chunk_size=cfg.chunk_size, num_demos=cfg.num_demos,
                      is_grasped_index=facts["is_grasped_index"])
    torch.manual_seed(cfg.seed)
    model = _build(cfg, facts, data)
    opt = torch.optim.AdamW(model.net.parameters(), lr=cfg.lr, betas=(0.95, 0.999), weight_decay=cfg.weight_decay)
    sched = get_cosine_schedule_with_warmup(opt, cfg.warmup_steps, cfg.iterations)
    ema = EMAModel(model.net.parameters(), power=cfg.ema_power, use_ema_warmup=True)
    gen = torch.Generator().manual_seed(cfg.seed)
    state = {"iteration": 0, "history": [], "best": -1.0, "wall_s": 0.0}
    resume = out / "resume.pt"
    if resume.exists():
        ck = torch.load(resume, weights_only=False)
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["opt"])
        sched.load_state_dict(ck["sched"])
        ema.load_state_dict(ck["ema"])
        gen.set_state(ck["gen"])
        state = ck["state"]
        logger.info("resumed at iteration %d", state["iteration"])
    ema_model = _build(cfg, facts, data)
    t0 = time.time() - state["wall_s"]
    bar = tqdm(range(state["iteration"], cfg.iterations), initial=state["iteration"], total=cfg.iterations,
               desc=f"train {cfg.env_id} {cfg.policy_type}")
    for it in bar:
        idx = torch.randint(0, len(data), (cfg.batch_size,), generator=gen)
        loss = model.compute_loss(data.obs[idx], data.actions[idx], generator=gen)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        ema.step(model.net.parameters())
        if it % 50 == 0:
            bar.set_postfix(loss=f"{loss.item():.4f}", best=state["best"])
        done = it + 1
        if done % cfg.eval_every == 0 or done == cfg.iterations:
            ema_model.load_state_dict(model.state_dict())
            ema.copy_to(ema_model.net.parameters())
            ema_model.eval()
            res = evaluate_policy(ema_model, cfg.env_id, num_episodes=cfg.eval_episodes, seed=cfg.eval_seed,
                                  max_episode_steps=cfg.max_episode_steps)
            state["history"].append({"iteration": done, "success_rate": res["success_rate"],
                                     "loss": float(loss.item()), "wall_s": time.time() - t0})
            logger.info("iteration %d: success %.2f", done, res["success_rate"])
            if res["success_rate"] >= state["best"]:
                state["best"] = res["success_rate"]
                state["best_iteration"] = done
                ema_model.save_pretrained(out / "best")
            state["iteration"] = done
            state["wall_s"] = time.time() - t0
            torch.save({"model": model.state_dict(), "opt": opt.state_dict(), "sched": sched.state_dict(),
                        "ema": ema.state_dict(), "gen": gen.get_state(), "state": state}, resume)
    return _final_card(cfg, out, data.num_episodes, state)


def _final_card(cfg: TrainConfig, out: Path, num_demos: int, state: dict) -> Path:
    from eve_gym.eval.metrics import wilson_interval
    from eve_gym.policies.modeling import GenerativeChunkPolicy
    from eve_gym.policies.rollout import evaluate_policy

    best = out / "best"
    policy = GenerativeChunkPolicy.from_pretrained(best)
    res = evaluate_policy(policy, cfg.env_id, num_episodes=cfg.final_eval_episodes, seed=cfg.final_eval_seed,
                          max_episode_steps=cfg.max_episode_steps, progress=True)
    k, n = sum(res["success_once"]), cfg.final_eval_episodes
    lo, hi = wilson_interval(k, n)
    card = {"env_id": cfg.env_id, "control_mode": cfg.control_mode, "policy_type": cfg.policy_type,
            "command": "eve-train " + " ".join(shlex.quote(a) for a in sys.argv[1:]),
            "train_config": dataclasses.asdict(cfg), "seed": cfg.seed, "num_demos": num_demos,
            "iterations": cfg.iterations, "best_iteration": state.get("best_iteration"),
            "wall_time_s": round(state["wall_s"], 1), "history": state["history"],
            "num_params": sum(p.numel() for p in policy.net.parameters()),
            "eval": {"episodes": n, "seed": cfg.final_eval_seed, "max_episode_steps": cfg.max_episode_steps,
                     "successes": k, "success_rate": k / n, "wilson95": [lo, hi],
                     "mean_length": sum(res["lengths"]) / n}}
    (best / "card.json").write_text(json.dumps(card, indent=2))
    (best / "README.md").write_text(
        f"# {cfg.policy_type} policy for {cfg.env_id} ({cfg.control_mode})\n\n"
        f"- success: {k}/{n} = {k / n:.2f} (Wilson 95% [{lo:.2f}, {hi:.2f}]), seeds {cfg.final_eval_seed}.."
        f"{cfg.final_eval_seed + n - 1}, horizon {cfg.max_episode_steps} steps\n"
        f"- trained: {cfg.iterations} iterations (best at {state.get('best_iteration')}), batch {cfg.batch_size}, "
        f"{num_demos} motion-planning demos, seed {cfg.seed}, wall {state['wall_s'] / 60:.1f} min on 2 CPU cores\n"
        f"- command: `{card['command']}`\n")
    logger.info("final: %d/%d success", k, n)
    return best


def main(argv: list[str] | None = None) -> None:
    import tyro

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    cfg = tyro.cli(TrainConfig, args=argv)
    print(train(cfg))


if __name__ == "__main__":
    main()
