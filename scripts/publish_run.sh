#!/bin/bash
# Copies the committed part of an eve-eval run folder into docs/results/<name>: the manifest, the
# per-episode records, the summaries and the Sankey PNGs of the named arms (not the HTML: ~5 MB each).
# Usage: scripts/publish_run.sh outputs/steering/PickCube-v1_qpos0.1 steering_PickCube-v1_qpos0.1 [ARM ...]
set -euo pipefail
src=$1; name=$2; shift 2
dst="$(dirname "$0")/../docs/results/$name"
mkdir -p "$dst"
cp "$src"/manifest.json "$src"/episodes.jsonl "$src"/summary.json "$src"/summary.txt "$dst"/
for arm in "$@"; do
  mkdir -p "$dst/sankey"
  cp "$src"/sankey/*__base_to_"$arm".png "$dst/sankey/"
done
echo "published $src -> $dst"
