#!/usr/bin/env bash
# Copies each finished training run's best checkpoint into the package (eve_gym/checkpoints/<name>/).
# Only the files the package needs travel: config.json, model.safetensors, card.json, README.md (and a pixel
# policy's vision.json).
set -euo pipefail
cd "$(dirname "$0")/.."
for run in runs/train/*/; do
  name=$(basename "$run")
  best="$run/best"
  [ -f "$best/card.json" ] || { echo "skip $name (no card yet: training or final evaluation unfinished)"; continue; }
  mkdir -p "eve_gym/checkpoints/$name"
  cp "$best/config.json" "$best/model.safetensors" "$best/card.json" "$best/README.md" "eve_gym/checkpoints/$name/"
  if [ -f "$best/vision.json" ]; then cp "$best/vision.json" "eve_gym/checkpoints/$name/"; fi
  echo "shipped $name ($(du -h "$best/model.safetensors" | cut -f1))"
done
