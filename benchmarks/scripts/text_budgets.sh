#!/usr/bin/env bash
# The text benchmark's budget sweep (docs/guides/text.md): each point one ablation of the
# text-sweep preset on heldout_valid, seeds 0-2, beside one plain fine-tuning reference. Every
# method (the random control among them) at 0.0003, 0.001, 0.003, 0.01, 0.03, 0.1 and 0.3 r,
# the coarse grid first (a decade apart), then the points between. heldout_test is not read.
#
# Each point, once its runs finish, is compacted into docs/results/text-budgets/<point>/
# (committed, beside the table the runner printed, and the finished runs' console lines with
# their wall time in runs.txt), and a point already there is skipped: the sweep resumes from
# the committed data on any clone. A point half run resumes from its runs folder.
#
# A point's 3 runs on 2 cores leave one idle a third of the time, so on 2 cores run two shards,
# each a run at a time: SHARD=0 SHARDS=2 JOBS=1 and SHARD=1 SHARDS=2 JOBS=1, side by side (the
# plain reference first, alone: every point is paired with it).
#
#   bash benchmarks/scripts/text_budgets.sh [RUNS]  RUNS: the raw ablations (default results/text-budgets)
#   dialmat sweep docs/results/text-budgets        the tables and each method's budget when done
set -euo pipefail
cd "$(dirname "$0")/../.."
runs=${1:-results/text-budgets}
data=docs/results/text-budgets
bin=${DIALMAT_BIN:-.venv/bin}
common=(--preset text-sweep --split heldout_valid --seeds 0,1,2 --jobs "${JOBS:-2}")
shard=${SHARD:-0} shards=${SHARDS:-1} index=-1
methods=(moment random freelb pgd fgm smart r3f neftune)

point() {  # point NAME ABLATE-ARGS...: run one point unless its compact results are there
    local name=$1
    shift
    index=$((index + 1))
    (( index % shards == shard )) || return 0  # another shard's point
    if [[ -f $data/$name/results.json ]]; then
        echo "$name: done (in $data)"
        return
    fi
    echo "$name: $(date -u +%H:%M:%S) starting"
    mkdir -p "$runs/$name"
    "$bin/dialmat" ablate "${common[@]}" "$@" --out "$runs/$name" 2> "$runs/$name/console.log"
    mkdir -p "$data/$name"
    "$bin/dialmat" report "$runs/$name" --compact "$data/$name/results.json" > /dev/null
    cp "$runs/$name/results.md" "$data/$name/results.md"
    tr '\r' '\n' < "$runs/$name/console.log" | grep -aE '^ +[a-z0-9-]+ seed [0-9]+: ' \
        > "$data/$name/runs.txt" || true
    echo "$name: $(date -u +%H:%M:%S) done"
}

point plain --variants plain
for budget in 0.003 0.03 0.0003 0.3 0.01 0.001 0.1; do
    for method in "${methods[@]}"; do
        point "$method-$budget" --variants "$method" --set "method.budget=$budget"
    done
done
