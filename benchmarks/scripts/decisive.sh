#!/usr/bin/env bash
# The decisive test (docs/guides/ablation.md): one ablation of the decisive preset, every arm at
# the budget the sweep chose for it (benchmarks/presets.py, ARMS), 10 seeds on pseudo_test,
# which it reads once.
#
# It outlives a session: the ablation runs in RUNS, and every minute its results.json so far is
# compacted into docs/results/decisive/ beside ablate.json (both committed). On a fresh clone,
# RUNS is seeded from those two files and the same ablation resumes: a run they hold finished is
# restored, not run again (benchmarks.ablate). Each finished run's console line (arm, seed, SR,
# PWSR, wall time) is kept in runs.txt there too: the cost per arm. At the end the page is made
# from the committed data.
#
#   bash benchmarks/scripts/decisive.sh [RUNS]   RUNS: the ablation's folder (default results/decisive)
set -euo pipefail
cd "$(dirname "$0")/../.."
runs=${1:-results/decisive}
data=docs/results/decisive
bin=${DIALMAT_BIN:-.venv/bin}

checkpoint() {  # the ablation's results so far, compact, into the committed folder
    [[ -f $runs/results.json ]] || return 0
    mkdir -p "$data"
    "$bin/dialmat" report "$runs" --compact "$data/results.json.new" > /dev/null 2>&1 || return 0
    mv "$data/results.json.new" "$data/results.json"
    cp "$runs/ablate.json" "$data/ablate.json"
    # the finished runs' lines so far, with those of earlier sessions (the bar's \r split off)
    tr '\r' '\n' < "$runs/console.log" | grep -aE '^ +[a-z0-9-]+ seed [0-9]+: SR' \
        | cat - "$data/runs.txt" 2> /dev/null | sort -u > "$data/runs.txt.new" || true
    mv "$data/runs.txt.new" "$data/runs.txt"
}

mkdir -p "$runs"
for f in ablate.json results.json; do  # a fresh clone: resume from the committed record
    [[ -f $runs/$f || ! -f $data/$f ]] || cp "$data/$f" "$runs/$f"
done
"$bin/dialmat" ablate --preset decisive --out "$runs" --jobs 2 2>> "$runs/console.log" &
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
"$bin/dialmat" report "$data" --page docs/results/decisive.md --notes docs/results/decisive.notes.md
