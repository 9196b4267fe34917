#!/usr/bin/env bash
# Seal a finished comparison run so that it can be kept in the repository (docs/methods.md, Gathering a
# comparison across machines): the policy exported from the run's final checkpoint.pt, and the run's
# episodes.csv (the training reward curve) and config.json. The checkpoint and its replay stay behind;
# policies.compare reads a sealed run's budget and counters from the manifest swarm-export wrote.
# Usage: scripts/seal_run.sh RUN_DIR DEST_DIR   (e.g. runs/compare/masac/seed1 results/compare/sealed/masac/seed1;
# not under a folder named runs/, which .gitignore keeps out of git)
set -euo pipefail
run=${1:?run folder}; dest=${2:?destination folder}
bin=$(dirname "$0")/../.venv/bin
[ -f "$run/checkpoint.pt" ] || { echo "seal_run: $run/checkpoint.pt not found" >&2; exit 2; }
mkdir -p "$dest"
"$bin/swarm-export" --checkpoint "$run/checkpoint.pt" --out "$dest/policy"
for f in episodes.csv config.json curriculum.json; do [ -f "$run/$f" ] && cp "$run/$f" "$dest/"; done
echo "sealed $run into $dest"
