"""Generate ManiSkill3 motion-planning demonstrations and convert them to a training controller.

``eve-demos --env PickCube-v1 --num 200 --control-mode pd_ee_delta_pos`` runs ManiSkill's own
motion planner (``mani_skill.examples.motionplanning.panda.run``, CPU backend, needs numpy<2) and
then ``mani_skill.trajectory.replay_trajectory`` to convert the joint-position demos into the
chosen controller with state observations. ``Fetch*`` envs (eve_gym.tasks.fetch_home) have no
planner solution: their demos come from the scripted joint-space expert
(:func:`generate_fetch_demos`, ``pd_joint_delta_pos``). Output layout, under ``--out`` (default ``demos/``)::

    <out>/<env_id>/motionplanning/trajectory.h5            planner output (pd_joint_pos, obs none)
    <out>/<env_id>/motionplanning/trajectory.state.<control_mode>.h5   converted, used by eve-train
"""
from __future__ import annotations

import logging
import subprocess
import sys
from pathlib import Path

from eve_gym.tasks.simpler_ids import SIMPLER_IDS

__all__ = ["demo_files", "generate_demos", "generate_fetch_demos", "generate_simpler_demos", "record_scripted_demos"]

logger = logging.getLogger(__name__)


def demo_files(out: str | Path, env_id: str, control_mode: str, obs_mode: str = "state") -> list[Path]:
    """The converted demo files for ``env_id`` in ``control_mode`` and ``obs_mode`` (replay may shard them)."""
    folder = Path(out) / env_id / "motionplanning"
    return sorted(folder.glob(f"trajectory.{obs_mode}.{control_mode}.physx_cpu*.h5"))


def _run(cmd: list[str]) -> None:
    logger.info("running: %s", " ".join(cmd))
    proc = subprocess.run(cmd, stdin=subprocess.DEVNULL)
    if proc.returncode != 0:
        raise RuntimeError(f"command failed with exit code {proc.returncode}: {' '.join(cmd)}")


def generate_demos(env_id: str, num: int, control_modes: list[str], out: str | Path = "demos",
                   num_procs: int = 2, seed_offset: int = 0, obs_mode: str = "state") -> list[Path]:
    """Plan ``num`` demos of ``env_id`` and convert them to each of ``control_modes``.

    Returns the converted ``.h5`` paths. Raises ``RuntimeError`` naming the failing command.
    """
    out = Path(out)
    if env_id in _simpler_ids():  # SimplerEnv-style tasks: the scripted expert, state or rgb observations
        if list(control_modes) != ["pd_ee_delta_pos"]:
            raise ValueError(f"--control-mode {control_modes}: the {env_id} expert acts in pd_ee_delta_pos only")
        return [generate_simpler_demos(env_id, num, out, obs_mode=obs_mode, seed_offset=seed_offset)]
    if env_id.startswith("Fetch"):  # no motion-planning solution for Fetch: the scripted expert
        return [generate_fetch_demos(env_id, num, out, seed_offset=seed_offset)]
    raw_dir = out / env_id / "motionplanning"
    raw = raw_dir / "trajectory.h5"
    if not raw.exists():
        raw_dir.mkdir(parents=True, exist_ok=True)
        _run([sys.executable, "-m", "mani_skill.examples.motionplanning.panda.run", "-e", env_id,
              "-n", str(num), "-b", "cpu", "--only-count-success", "--record-dir", str(out),
              "--traj-name", "trajectory", "--num-procs", str(num_procs)])
    paths = []
    for mode in control_modes:
        if not demo_files(out, env_id, mode):
            _run([sys.executable, "-m", "mani_skill.trajectory.replay_trajectory", "--traj-path",
                  str(raw), "-c", mode, "-o", "state", "--save-traj", "-b", "cpu",
                  "--num-envs", str(num_procs)])
        found = demo_files(out, env_id, mode)
        if not found:
            raise RuntimeError(f"replay produced no file for {env_id} {mode} in {raw_dir}")
        paths.extend(found)
    return paths


def _simpler_ids() -> tuple[str, ...]:
    return SIMPLER_IDS


def generate_fetch_demos(env_id: str, num: int, out: str | Path = "demos", *, seed_offset: int = 0,
                         max_tries: int | None = None) -> Path:
    """Record ``num`` successful episodes of the scripted Fetch expert (``pd_joint_delta_pos``).

    Runs :class:`eve_gym.tasks.fetch_expert.FetchExpert` on ``env_id`` (CPU, state obs) from seed
    ``seed_offset`` on, and keeps only the episodes that succeed at some step, through ManiSkill's
    ``RecordEpisode``. The file lands where :func:`demo_files` looks for ``pd_joint_delta_pos``
    demos (``<out>/<env_id>/motionplanning/trajectory.state.pd_joint_delta_pos.physx_cpu.h5``),
    so eve-train reads it as it reads converted motion-planning demos. An existing file is kept.

    Raises:
        RuntimeError: If fewer than ``num`` episodes succeed within ``max_tries`` seeds
            (default ``3 * num``); the successful ones are still saved.
    """
    import eve_gym.tasks.fetch_home  # noqa: F401, PLC0415  keeps mani_skill off eve-demos --help; (registers the Fetch envs)
    from eve_gym.tasks.fetch_expert import FetchExpert  # noqa: PLC0415  keeps mani_skill off eve-demos --help

    def episode(env, seed: int) -> bool:
        env.reset(seed=seed)
        expert = FetchExpert(env)
        succeeded = False
        for _ in range(getattr(env.spec, "max_episode_steps", None) or 200):
            *_, info = env.step(expert.act())
            succeeded |= bool(info["success"][0])
        return succeeded

    return record_scripted_demos(env_id, out, episode, num=num, obs_mode="state", control_mode="pd_joint_delta_pos",
                                 source_desc="eve_gym.tasks.fetch_expert.FetchExpert", seed_offset=seed_offset,
                                 max_tries=max_tries)


def record_scripted_demos(env_id: str, out, episode, *, num: int, obs_mode: str, control_mode: str,
                          source_desc: str, seed_offset: int = 0, max_tries: int | None = None,
                          max_episode_steps: int | None = None) -> Path:
    """Records ``num`` successful episodes of a scripted expert through ManiSkill's ``RecordEpisode``.

    ``episode(env, seed) -> bool`` runs one episode from ``env.reset(seed=seed)`` and says whether it
    succeeded; only successful ones are saved, to
    ``<out>/<env_id>/motionplanning/trajectory.<obs_mode>.<control_mode>.physx_cpu.h5`` (where
    :func:`demo_files` looks). Seeds ``seed_offset, seed_offset + 1, ...``; an existing file is kept.

    Raises:
        RuntimeError: If fewer than ``num`` episodes succeed within ``max_tries`` seeds
            (default ``3 * num``); the successful ones are still saved.
    """
    import gymnasium as gym  # noqa: PLC0415  keeps gymnasium off eve-demos --help
    from mani_skill.utils.wrappers.record import RecordEpisode  # noqa: PLC0415  keeps mani_skill off eve-demos --help

    folder = Path(out) / env_id / "motionplanning"
    name = f"trajectory.{obs_mode}.{control_mode}.physx_cpu"
    path = folder / f"{name}.h5"
    if path.exists():
        return path
    env = gym.make(env_id, obs_mode=obs_mode, control_mode=control_mode, sim_backend="cpu", render_backend="cpu",
                   **({"max_episode_steps": max_episode_steps} if max_episode_steps else {}))
    env = RecordEpisode(env, str(folder), save_trajectory=True, trajectory_name=name, save_video=False,
                        save_on_reset=False, record_reward=True, source_type="scripted", source_desc=source_desc)
    kept, tries = 0, 0
    max_tries = 3 * num if max_tries is None else int(max_tries)
    try:
        while kept < num and tries < max_tries:
            succeeded = bool(episode(env, seed_offset + tries))
            tries += 1
            env.flush_trajectory(save=succeeded)
            kept += succeeded
            logger.info("%s seed %d: success=%s (%d/%d kept)", env_id, seed_offset + tries - 1, succeeded, kept, num)
    finally:
        env.close()
    if kept < num:
        raise RuntimeError(f"only {kept}/{num} expert episodes of {env_id} succeeded in {tries} seeds ({path})")
    return path


def generate_simpler_demos(env_id: str, num: int, out="demos", *, obs_mode: str = "state", seed_offset: int = 0,
                           max_tries: int | None = None, horizon: int = 160):
    """Records ``num`` successful expert episodes (``pd_ee_delta_pos``) with ManiSkill's ``RecordEpisode``.

    ``obs_mode="state"`` writes ``trajectory.state.pd_ee_delta_pos.physx_cpu.h5`` (what eve-train reads);
    ``"rgb"`` writes ``trajectory.rgb.pd_ee_delta_pos.physx_cpu.h5``, whose observations hold the policy
    camera's uint8 image (``obs/sensor_data/policy_camera/rgb``), qpos, qvel and tcp_pose. Both under
    ``<out>/<env_id>/motionplanning/`` (the layout of :func:`demo_files`). An existing file is kept.

    Raises:
        RuntimeError: fewer than ``num`` successes within ``max_tries`` seeds (default 3 num); the
            successful ones are still saved.
    """
    from eve_gym.tasks.simpler_expert import run_expert_episode  # noqa: PLC0415  keeps mani_skill off eve-demos --help; the simulator: imported when demos are recorded

    if env_id not in SIMPLER_IDS:
        raise KeyError(f"{env_id!r} is not a SimplerEnv-style task; known: {sorted(SIMPLER_IDS)}")
    return record_scripted_demos(env_id, out, lambda env, seed: run_expert_episode(env, seed, horizon)["success_once"],
                                 num=num, obs_mode=obs_mode, control_mode="pd_ee_delta_pos",
                                 source_desc="eve_gym.tasks.simpler_expert.expert_action", seed_offset=seed_offset,
                                 max_tries=max_tries, max_episode_steps=horizon)
