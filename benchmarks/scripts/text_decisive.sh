#!/usr/bin/env bash
# The text benchmark's decisive run (docs/guides/text.md): one ablation of the text preset,
# every arm at the budget its sweep chose on heldout_valid (benchmarks/kinds/text/presets.py,
# ARMS), 10 seeds on heldout_test, which it reads once.
#
# It outlives a session as decisive.sh does: the ablation runs in RUNS, and every minute its
# results.json so far is compacted into docs/results/text/ beside ablate.json (both
# committed). On a fresh clone RUNS is seeded from those two files and the same ablation
# resumes: a run they hold finished is restored, not run again. Each finished run's console
# line (arm, seed, accuracies, wall time) is kept in runs.txt there: the cost per arm. At the
# end the page is made from the committed data.
#
#   bash benchmarks/scripts/text_decisive.sh [RUNS]   RUNS: the ablation's folder (default results/text)
set -euo pipefail
cd "$(dirname "$0")/../.."
runs=${1:-results/text}
data=docs/results/text
bin=${DIALMAT_BIN:-.venv/bin}

checkpoint() {  # the ablation's results so far, compact, into the committed folder
    [[ -f $runs/results.json ]] || return 0
    mkdir -p "$data"
    "$bin/dialmat" report "$runs" --compact "$data/results.json.new" > /dev/null 2>&1 || return 0
    mv "$data/results.json.new" "$data/results.json"
    cp "$runs/ablate.json" "$data/ablate.json"
    tr '\r' '\n' < "$runs/console.log" | grep -aE '^ +[a-z0-9-]+ seed [0-9]+: held-out' \
        | cat - "$data/runs.txt" 2> /dev/null | sort -u > "$data/runs.txt.new" || true
    mv "$data/runs.txt.new" "$data/runs.txt"
}

mkdir -p "$runs"
for f in ablate.json results.json; do  # a fresh clone: resume from the committed record
    [[ -f $runs/$f || ! -f $data/$f ]] || cp "$data/$f" "$runs/$f"
done
"$bin/dialmat" ablate --preset text --out "$runs" --jobs 2 2>> "$runs/console.log" &
ablation=$!
trap 'kill $ablation 2> /dev/null' EXIT
while kill -0 $ablation 2> /dev/null; do
    sleep 60
    checkpoint
done
wait $ablation
trap - EXIT
checkpoint
cp "$runs/results.md" "$data/results.md"
"$bin/dialmat" report "$data" --page docs/results/text.md --notes docs/results/text.notes.md
