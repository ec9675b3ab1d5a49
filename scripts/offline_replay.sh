#!/bin/bash
# Offline evaluation of the shipped models on recorded drives (docs/results.md, "Offline replay"):
# for each test terrain, two held-out drives of the terrain plant from `optcar collect` (seed 7, never
# a fine-tuning seed): one at the terrain's safe speed, one up to 6 m/s. `optcar replay` then gives the
# open-loop errors of every shipped forward model and of the DBM a team deploys there (the identified
# parameters that Table 1 uses, eval.table1.IDENTIFIED_FOR), and the results become one table.
#   usage: [OUT=runs/offline] [MINUTES=3] bash scripts/offline_replay.sh
set -eu
cd "$(dirname "$0")/.."
OUT=${OUT:-runs/offline}
MINUTES=${MINUTES:-3}
PY=${OPTCAR_PYTHON:-python}
export PYTHONPATH=$PWD/optcar_core${PYTHONPATH:+:$PYTHONPATH}
models=(optcar-ft-rs optcar-ft-r anycar-ft-r optcar-specialist optcar-pretrained anycar-pretrained)
model_args=(); for m in "${models[@]}"; do model_args+=(--model "$m"); done
sysid_dir=optcar_core/optcar_core/checkpoints/sysid
for terrain in road wet_grass_slope vegetation_dirt cart_pulling; do
    identified=$("$PY" -c "from optcar_core.eval.table1 import IDENTIFIED_FOR; print(IDENTIFIED_FOR['$terrain'])")
    for drive in safe fast; do
        bag="$OUT/bags/$terrain-$drive" rep="$OUT/replay/$terrain-$drive"
        speed=(); [ "$drive" = fast ] && speed=(--max-speed 6)
        [ -e "$bag" ] || "$PY" -m optcar_core.cli collect --terrain "$terrain" --minutes "$MINUTES" --seed 7 "${speed[@]}" \
            --out "$bag" --no-progress --json > /dev/null
        [ -f "$rep/summary.json" ] || "$PY" -m optcar_core.cli replay "$bag" "${model_args[@]}" --dbm "$sysid_dir/$identified.yaml" \
            --terrain "$terrain" --no-commands --out "$rep" --json > /dev/null
        echo "$terrain $drive: $rep/report.md"
    done
done
# One table: ADE of the position at 50 steps (1 s) for every model and drive, and in the fastest bin
# with instants (the speed of the state the prediction starts from).
"$PY" - "$OUT" <<'PY'
import json, sys
from pathlib import Path
out = Path(sys.argv[1])
order = ["road", "wet_grass_slope", "vegetation_dirt", "cart_pulling"]
runs = sorted((out / "replay").glob("*/summary.json"),
              key=lambda p: (order.index(p.parent.name.rsplit("-", 1)[0]), p.parent.name.endswith("fast")))
cols, table, fast = [], {}, {}
for p in runs:
    s = json.loads(p.read_text())
    name = p.parent.name
    cols.append(name)
    edges = s["speed_bins"]
    for c in s["checkpoints"]:
        label = c["name"] if c["arch"] != "dbm" else "DBM (identified)"
        table.setdefault(label, {})[name] = c["overall"]["ade_pos_50"]
        bins = [b for b in c["speed_bins"] if b.get("count", 0) >= 20]
        if bins:
            b = bins[-1]
            fast.setdefault(label, {})[name] = (b["ade_pos_50"], b["low"], b["count"])
lines = ["| model | " + " | ".join(cols) + " |", "|---|" + "---:|" * len(cols)]
for label, row in table.items():
    best = {c: min(r[c] for r in table.values() if c in r) for c in cols}
    lines.append(f"| {label} | " + " | ".join(
        (f"**{row[c]:.3f}**" if row[c] == best[c] else f"{row[c]:.3f}") if c in row else "" for c in cols) + " |")
lines += ["", "ADE@50 in the fastest speed bin with at least 20 instants (from the bin's lower edge, m/s):", "",
          "| model | " + " | ".join(cols) + " |", "|---|" + "---:|" * len(cols)]
for label, row in fast.items():
    lines.append(f"| {label} | " + " | ".join(f"{row[c][0]:.3f} (≥{row[c][1]:g}, n={row[c][2]})" if c in row else ""
                                          for c in cols) + " |")
(out / "offline_replay.md").write_text("\n".join(lines) + "\n")
print("\n".join(lines))
PY
