#!/usr/bin/env bash
# Retrains every shipped checkpoint (two queues in parallel, one thread each, ~3 h on 2 cores).
# Demos first: eve-demos --env PickCube-v1 --env PushCube-v1 --env StackCube-v1 --env PullCube-v1
#              eve-demos --env FetchPick-v1 --num 150 --out demos
#              eve-demos --env FetchOpen-v1 --num 86 --seed-offset 64 --out outputs/demos_open_b
#              the pixel policy's 600 rgb demos in outputs/pix_demos600: docs/simpler.md (two eve-demos runs, one folder)
# Resumable: rerun the same script after an interruption. Then `scripts/ship_checkpoints.sh`.
set -euo pipefail
cd "$(dirname "$0")/.."
T=".venv/bin/eve-train --num-threads 1"
queue_a() {
  $T --env-id PickCube-v1 --iterations 5000 --eval-every 1250 --eval-episodes 10 --max-episode-steps 150 --out runs/train/PickCube-v1-diffusion
  $T --env-id PushCube-v1 --iterations 5000 --eval-every 1250 --eval-episodes 10 --max-episode-steps 100 --out runs/train/PushCube-v1-diffusion
  $T --env-id PickCube-v1 --policy-type flow_matching --iterations 5000 --eval-every 1250 --eval-episodes 10 --max-episode-steps 150 --out runs/train/PickCube-v1-flow
  $T --env-id PushCube-v1 --policy-type flow_matching --iterations 5000 --lr 1e-3 --eval-every 1250 --eval-episodes 10 --max-episode-steps 100 --out runs/train/PushCube-v1-flow
  $T --env-id PutCubeOnPlate-v1 --obs-mode rgb --policy-type flow_matching --demos-dir outputs/pix_demos600 --iterations 10000 --batch-size 64 --lr 1e-3 --warmup-steps 300 --image-shift 4 --max-episode-steps 100 --eval-every 2500 --eval-episodes 10 --out runs/train/PutCubeOnPlate-v1-pixel-flow
}
queue_b() {
  $T --env-id StackCube-v1 --iterations 10000 --eval-every 2500 --eval-episodes 10 --max-episode-steps 250 --out runs/train/StackCube-v1-diffusion
  $T --env-id FetchPick-v1 --control-mode pd_joint_delta_pos --policy-type flow_matching --demos-dir demos --max-episode-steps 200 --iterations 6000 --lr 1e-3 --eval-every 1500 --eval-episodes 10 --out runs/train/FetchPick-v1-flow
  $T --env-id FetchOpen-v1 --control-mode pd_joint_delta_pos --policy-type flow_matching --demos-dir outputs/demos_open_b --max-episode-steps 200 --iterations 6000 --lr 1e-3 --eval-every 1500 --eval-episodes 10 --out runs/train/FetchOpen-v1-flow
}
mkdir -p runs/train
queue_a > runs/train/queue_a.log 2>&1 &
queue_b > runs/train/queue_b.log 2>&1 &
wait
