#!/bin/bash
# Copies the committed part of an eve-eval run folder into docs/results/<name>: the manifest, the
# per-episode records (compressed: episodes.jsonl.gz, the same lines, reproducible bytes; every reader
# of records takes either form, eve_gym.runs.read_records), the summaries and the Sankey PNGs
# of the named arms (not the HTML: ~5 MB each).
# Usage: scripts/publish_run.sh outputs/steering/PickCube-v1_qpos0.1 steering_PickCube-v1_qpos0.1 [ARM ...]
set -euo pipefail
src=$1; name=$2; shift 2
root="$(cd "$(dirname "$0")/.." && pwd)"
PY=${PY:-$root/.venv/bin/python}
dst="$root/docs/results/$name"
mkdir -p "$dst"
rm -f "$dst"/episodes.jsonl "$dst"/episodes.jsonl.gz
cp "$src"/manifest.json "$src"/summary.json "$src"/summary.txt "$dst"/
for f in episodes.jsonl.gz episodes.jsonl; do  # NOTE: the reading order of eve_gym.runs.episodes_files
  if [ -f "$src/$f" ]; then cp "$src/$f" "$dst/"; fi
done
PYTHONPATH="$root${PYTHONPATH:+:$PYTHONPATH}" "$PY" -c \
  'import sys; from eve_gym.runs import compress_records; compress_records(sys.argv[1])' "$dst"
for arm in "$@"; do
  mkdir -p "$dst/sankey"
  cp "$src"/sankey/*__base_to_"$arm".png "$dst/sankey/"
done
echo "published $src -> $dst"
