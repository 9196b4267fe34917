#!/usr/bin/env bash
# Ship a trained policy: export it, score it on world1..world5 (100 unseen episodes each) through
# onnxruntime, record the scores in its manifest, and write the training curve and the robustness
# sweep beside it. Usage: scripts/ship_policy.sh RUN_DIR OUT_DIR [EPISODES] [CHECKPOINT]
# (CHECKPOINT defaults to RUN_DIR/checkpoint.pt; scripts/select_checkpoint.py picks one on validation seeds)
set -euo pipefail
run=${1:?run folder}; out=${2:?output folder}; episodes=${3:-100}; ckpt=${4:-$run/checkpoint.pt}
bin=$(dirname "$0")/../.venv/bin
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
"$bin/swarm-export" --checkpoint "$ckpt" --out "$tmp/policy"
"$bin/swarm-eval" --policy "$tmp/policy" --world world1,world2,world3,world4,world5 --episodes "$episodes" --seed 0 \
    --json "$tmp/eval.json" --plot "$tmp/trajectory.png" --metrics-plot "$tmp/metrics.png"
"$bin/swarm-export" --checkpoint "$ckpt" --out "$out" --evaluation "$tmp/eval.json"
cp "$tmp"/trajectory_world*.png "$out/"
"$bin/python" - "$out" "$tmp/eval.json" <<'PY'
import json, sys
from pathlib import Path
from sim.plotting import plot_metrics
out, ev = Path(sys.argv[1]), json.loads(Path(sys.argv[2]).read_text())
for s in ev.values():
    s["policy"] = str(out)  # it was scored as a temporary export of the same graphs
(out / "eval.json").write_text(json.dumps(ev, indent=2))
plot_metrics(ev, out / "metrics.png", title=f"{out} on world1..world5 (p_drop=0)")
PY
for p in 0.1 0.2 0.3 0.5; do
    "$bin/swarm-eval" --policy "$out" --world world5 --episodes "$episodes" --seed 0 --p-drop "$p" --json "$tmp/drop_$p.json"
done
"$bin/python" - "$out" "$tmp" <<'PY'
import json, sys
from pathlib import Path
out, tmp = Path(sys.argv[1]), Path(sys.argv[2])
ev = json.loads((out / "eval.json").read_text())
rows = {"0.0": ev["world5"]} | {p: json.loads((tmp / f"drop_{p}.json").read_text()) for p in ("0.1", "0.2", "0.3", "0.5")}
(out / "robustness_world5.json").write_text(json.dumps({p: {k: s[k] for k in ("sr", "sr_ci", "fkr", "fkr_ci", "episodes")} for p, s in rows.items()}, indent=2))
from sim.plotting import plot_metrics
plot_metrics({f"p_drop {p}": s for p, s in rows.items()}, out / "robustness_world5.png", title="world5, teammate updates dropped (masked)")
PY
if [ -f "$run/selection.json" ] && [ ! -f "$run/episodes.csv" ]; then  # a policies.distill run: its validation rounds
    shipped_round=$("$bin/python" -c "import sys; from policies.checkpoint import load; print(load(sys.argv[1])['counters']['rounds'])" "$ckpt")
    "$bin/python" -m policies.distill --out "$run" --plot "$out/training_curve.png" --mark-round "$shipped_round"
else
    shipped_ep=$("$bin/python" -c "import sys; from policies.checkpoint import load; print(load(sys.argv[1])['counters']['episodes'])" "$ckpt")
    "$bin/python" -m policies.curves "$run" --out "$out/training_curve.png" --mark-episode "$shipped_ep"
fi
mkdir -p "$out/training"
for f in config.json curriculum.json resumes.jsonl selection.log selection.json episodes.csv; do [ -f "$run/$f" ] && cp "$run/$f" "$out/training/"; done
cat > "$out/COMMAND.md" <<TXT
# How this policy was produced

\`\`\`bash
$(cat "$run/command.txt" 2>/dev/null || echo "swarm-train --config <see training/config.json> --out $run")
scripts/select_checkpoint.py $run    # validation seed 1; picked $ckpt
scripts/ship_policy.sh $run $out $episodes $ckpt
\`\`\`

Training resumes (each session's command line, with overrides) are in \`training/resumes.jsonl\`.
TXT
echo "shipped $out"
