#!/usr/bin/env bash
# A decisive run: one ablation of a preset whose every arm runs at the budget its sweep chose,
# 10 seeds on the split it reads once. By default dialgrid's (docs/guides/ablation.md: the
# decisive preset, on pseudo_test, budgets in benchmarks/presets.py ARMS); NAME=text runs the
# text benchmark's (docs/guides/text.md: the text preset on heldout_test, budgets in
# benchmarks/kinds/text/presets.py CHOSEN).
#
# It outlives a session: the ablation runs in RUNS, and every minute its results.json so far is
# compacted into docs/results/NAME/ beside ablate.json (both committed). On a fresh clone,
# RUNS is seeded from those two files and the same ablation resumes: a run they hold finished is
# restored, not run again (benchmarks.runner.ablate). Each finished run's console line (arm, seed, its
# metrics, wall time) is kept in runs.txt there too: the cost per arm. At the end the page
# docs/results/NAME.md is made from the committed data.
#
#   bash benchmarks/scripts/decisive.sh [RUNS]   RUNS: the ablation's folder (default results/NAME)
#   NAME=text bash benchmarks/scripts/decisive.sh
set -euo pipefail
cd "$(dirname "$0")/../.."
name=${NAME:-decisive}  # the preset, and the name of its results folder and page
runs=${1:-results/$name}
data=docs/results/$name
bin=${DIALMAT_BIN:-.venv/bin}

checkpoint() {  # the ablation's results so far, compact, into the committed folder
    [[ -f $runs/results.json ]] || return 0
    mkdir -p "$data"
    "$bin/dialmat" report "$runs" --compact "$data/results.json.new" > /dev/null 2>&1 || return 0
    mv "$data/results.json.new" "$data/results.json"
    cp "$runs/ablate.json" "$data/ablate.json"
    # the finished runs' lines so far (the bar's \r split off), the latest first, then those of
    # earlier sessions; one line per run: a run made again (its arm's config changed) replaces
    # its old line, and a restored run keeps its own
    tr '\r' '\n' < "$runs/console.log" | grep -aE '^ +[a-z0-9-]+ seed [0-9]+: ' | tac \
        | cat - "$data/runs.txt" 2> /dev/null | awk '!seen[$1 " " $3]++' | sort \
        > "$data/runs.txt.new" || true
    mv "$data/runs.txt.new" "$data/runs.txt"
}

mkdir -p "$runs"
for f in ablate.json results.json; do  # a fresh clone: resume from the committed record
    [[ -f $runs/$f || ! -f $data/$f ]] || cp "$data/$f" "$runs/$f"
done
"$bin/dialmat" ablate --preset "$name" --out "$runs" --jobs 2 2>> "$runs/console.log" &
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
"$bin/dialmat" report "$data" --page "docs/results/$name.md" --notes "docs/results/$name.notes.md"
