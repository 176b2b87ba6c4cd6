"""Generate ManiSkill3 motion-planning demonstrations and convert them to a training controller.

``eve-demos --env PickCube-v1 --num 200 --control-mode pd_ee_delta_pos`` runs ManiSkill's own
motion planner (``mani_skill.examples.motionplanning.panda.run``, CPU backend, needs numpy<2) and
then ``mani_skill.trajectory.replay_trajectory`` to convert the joint-position demos into the
chosen controller with state observations. Output layout, under ``--out`` (default ``demos/``)::

    <out>/<env_id>/motionplanning/trajectory.h5            planner output (pd_joint_pos, obs none)
    <out>/<env_id>/motionplanning/trajectory.state.<control_mode>.h5   converted, used by eve-train
"""
from __future__ import annotations

import argparse
import logging
import subprocess
import sys
from pathlib import Path

__all__ = ["demo_files", "generate_demos", "main"]

logger = logging.getLogger(__name__)


def demo_files(out: str | Path, env_id: str, control_mode: str) -> list[Path]:
    """The converted demo files for ``env_id`` in ``control_mode`` (replay may shard them)."""
    folder = Path(out) / env_id / "motionplanning"
    return sorted(folder.glob(f"trajectory.state.{control_mode}.physx_cpu*.h5"))


def _run(cmd: list[str]) -> None:
    logger.info("running: %s", " ".join(cmd))
    proc = subprocess.run(cmd, stdin=subprocess.DEVNULL)
    if proc.returncode != 0:
        raise RuntimeError(f"command failed with exit code {proc.returncode}: {' '.join(cmd)}")


def generate_demos(env_id: str, num: int, control_modes: list[str], out: str | Path = "demos",
                   num_procs: int = 2, seed_offset: int = 0) -> list[Path]:
    """Plan ``num`` demos of ``env_id`` and convert them to each of ``control_modes``.

    Returns the converted ``.h5`` paths. Raises ``RuntimeError`` naming the failing command.
    """
    out = Path(out)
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


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="eve-demos", description=__doc__.splitlines()[0])
    p.add_argument("--env", action="append", required=True, help="ManiSkill env id (repeatable)")
    p.add_argument("--num", type=int, default=200, help="successful demos per env")
    p.add_argument("--control-mode", action="append", default=None,
                   help="controller(s) to convert to (default pd_ee_delta_pos)")
    p.add_argument("--out", default="demos")
    p.add_argument("--num-procs", type=int, default=2)
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    for env_id in a.env:
        for path in generate_demos(env_id, a.num, a.control_mode or ["pd_ee_delta_pos"], a.out,
                                   a.num_procs):
            print(path)


if __name__ == "__main__":
    main()
