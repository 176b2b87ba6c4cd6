#!/bin/bash
# Regenerates docs/results/replay/: small unsteered and steered runs, made under the pinned CPU numerics
# (eve_gym/numerics.py), that tests/test_replay.py reruns from their manifests' commands, episode by episode.
# Each folder holds what scripts/publish_run.sh publishes (manifest, records, summaries). ~5 minutes on 2 cores.
# Usage: scripts/make_replay_records.sh [NAME ...]   (no names: every folder)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
# NOTE: a relative --out: a manifest records its command, and shipped JSON holds no absolute paths
tmp=outputs/replay
rm -rf "$tmp"
want=("$@")
run() {
  local name=$1; shift
  if [ ${#want[@]} -gt 0 ] && [[ ! " ${want[*]} " =~ " $name " ]]; then return; fi
  "$PY" -m eve_gym.cli.eval "$@" --workers 1 --out "$tmp/$name"
  rm -rf "docs/results/replay/$name"
  bash scripts/publish_run.sh "$tmp/$name" "replay/$name"
}
# the diffusion policy, nominal PickCube: unsteered, oracle at every replan, the default ensemble
run PickCube-v1_diffusion --tasks PickCube-v1 --arms base always ensemble --episodes 2 --num-candidates 8
# the flow policy under a joint-noise shift, at the flow guidance scale the published flow runs use
run PushCube-v1_qpos0.1_flow --tasks PushCube-v1@qpos0.1 --policy PushCube-v1-flow --guidance-scale 7.5 \
  --arms base always_pivot --episodes 2 --num-candidates 8 --max-episode-steps 60
# the pixel flow policy under a lighting variant, Pivot every replan with the answer held
run PutCubeOnPlatePixels-v1_light0.5 --tasks PutCubeOnPlatePixels-v1@light0.5 --arms base always_pivot_hold \
  --episodes 2 --num-candidates 8 --max-episode-steps 40
