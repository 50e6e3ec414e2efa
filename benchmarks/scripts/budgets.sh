#!/usr/bin/env bash
# The budget sweep of docs/notes/budgets.md, round two: each point one ablation on pseudo_valid,
# seeds 0-3, beside one w/o MAT reference, with robust accuracy for the frontier (each point at
# 0.1 r and at its own budget, w/o MAT at every radius a point uses). In the order the note
# fixed: w/o MAT, then the new points a budget at a time (0.001, 0.0003, 0.01 r), then round
# one's points again, which had robust accuracy off, then any point plan.json adds.
#
# Each point, once its four runs finish, is compacted into docs/results/budgets/<point>/ (a few
# kB, committed, beside the table the runner printed and its runs' console lines with their
# wall time, runs.txt). A point whose committed results hold robust accuracy is skipped, so the
# sweep resumes from the committed data on any clone. A point half run resumes from its runs
# folder (dialmat ablate resumes). A rerun of round one's point is checked against round one's
# record (git, at ROUND_ONE): reruns.txt says, per point, whether every episode came out the same.
#
#   bash benchmarks/scripts/budgets.sh [RUNS]     RUNS: the raw ablations (default results/budgets)
#   dialmat sweep docs/results/budgets           the table, and each method's budget when done
set -euo pipefail
cd "$(dirname "$0")/../.."
runs=${1:-results/budgets}
data=docs/results/budgets
bin=${DIALMAT_BIN:-.venv/bin}
# progress on: --no-progress would also silence each finished run's line, runs.txt's source
common=(--preset decisive --split pseudo_valid --seeds 0,1,2,3 --jobs 2)
ladder='[0.0003,0.001,0.003,0.01,0.03,0.1,0.3,3]'  # w/o MAT's radii: each point's own, and 0.1
ROUND_ONE=6ef9fbcf6907953e736d853f0b41e41fef5606fa  # the last commit of round one's points
methods=(moment random fgm freelb smart r3f neftune pgd)

measured() {  # measured NAME: its committed results hold robust accuracy (round two's)
    "$bin/python" - "$data/$1/results.json" 2> /dev/null << 'EOF'
import json, sys
overrides = json.load(open(sys.argv[1]))["config"]["overrides"]
sys.exit(0 if overrides.get("eval", {}).get("robust_radii") else 1)
EOF
}

reproduced() {  # reproduced NAME: does the rerun give round one's outcome on every episode?
    local before=$runs/$1.round-one.json
    git show "$ROUND_ONE:$data/$1/results.json" > "$before" 2> /dev/null || return 0  # a new point
    "$bin/python" - "$1" "$before" "$data/$1/results.json" >> "$data/reruns.txt" << 'EOF'
import sys
from benchmarks.results import store
name, before, after = sys.argv[1], store.load(sys.argv[2]), store.load(sys.argv[3])
def outcomes(results):
    return {(r["variant"], r["seed"]): {e["key"]: (e["success"], e["steps"]) for e in r["episodes"]}
            for r in results["runs"]}
old, new = outcomes(before), outcomes(after)
differ = {run: sum(old[run][k] != new[run].get(k) for k in old[run]) for run in old}
if old.keys() == new.keys() and not any(differ.values()):
    print(f"{name}: every episode of its {len(old)} runs as in round one")
else:
    runs = ", ".join(f"{v} seed {s}: {n} of {len(old[v, s])}" for (v, s), n in differ.items() if n)
    print(f"{name}: differs from round one ({runs or 'other runs'} episodes differ)")
EOF
    sort -u -o "$data/reruns.txt" "$data/reruns.txt"
}

point() {  # point NAME RADII ABLATE-ARGS...: run one point unless it is committed, measured
    local name=$1 radii=$2
    shift 2
    if measured "$name"; then
        echo "$name: done (in $data)"
        return
    fi
    echo "$name: $(date -u +%H:%M:%S) starting"
    mkdir -p "$runs/$name"
    "$bin/dialmat" ablate "${common[@]}" --set "eval.robust_radii=$radii" "$@" \
        --out "$runs/$name" 2>> "$runs/$name/console.log"  # appended: a resumed point keeps all
    mkdir -p "$data/$name"
    "$bin/dialmat" report "$runs/$name" --compact "$data/$name/results.json" > /dev/null
    cp "$runs/$name/results.md" "$data/$name/results.md"
    tr '\r' '\n' < "$runs/$name/console.log" | grep -aE '^ +[a-z0-9-]+ seed [0-9]+: ' \
        > "$data/$name/runs.txt" || true
    reproduced "$name"
    echo "$name: $(date -u +%H:%M:%S) done"
}

method() {  # method METHOD BUDGET: that point, at 0.1 r and at its own budget
    local name=$1 budget=$2 radii
    radii=$(awk -v b="$budget" 'BEGIN { print (b < 0.1 ? "[" b ",0.1]" : b > 0.1 ? "[0.1," b "]" : "[0.1]") }')
    local set=(--set "policy.mat.options.budget=$budget")
    case $name in
        # MAT and its two controls: eps and step_size are the budget too (the methods guide)
        moment) point "$name-$budget" "$radii" --variants dialmat "${set[@]}" \
            --set "policy.mat.eps=$budget" --set "policy.mat.step_size=$budget" ;;
        random | fgm) point "$name-$budget" "$radii" --variants "dialmat-$name" "${set[@]}" \
            --set "policy.mat.eps=$budget" --set "policy.mat.step_size=$budget" ;;
        pgd) point "$name-$budget" "$radii" --variants dialmat --set policy.mat.method=pgd \
            "${set[@]}" ;;
        *) point "$name-$budget" "$radii" --variants "dialmat-$name" "${set[@]}" ;;
    esac
}

point no-mat "$ladder" --variants dialmat-no-mat
for budget in 0.001 0.0003 0.01 0.003 0.03 0.3; do  # round two's budgets, then round one's
    for name in "${methods[@]}"; do
        method "$name" "$budget"
    done
done
method smart 3
# then any extension the rule asks for: a point added to plan.json (its method's next ladder step)
"$bin/python" -c 'import json, sys
for m, bs in json.load(open(sys.argv[1])).items(): print("\n".join(f"{m} {b:g}" for b in bs))' \
    "$data/plan.json" | while read -r name budget; do method "$name" "$budget" < /dev/null; done
