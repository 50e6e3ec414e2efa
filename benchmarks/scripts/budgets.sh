#!/usr/bin/env bash
# The budget sweep of docs/notes/budgets.md: each point one ablation on pseudo_valid, seeds 0-3,
# beside one w/o MAT reference, in the order the note fixed (the reference and MAT first, then
# the grid round by round, then R3F's and SMART's extra points).
#
# Each point, once its four runs finish, is compacted into docs/results/budgets/<point>/ (a few
# kB, committed, beside the table the runner printed), and a point already there is skipped: the sweep resumes from the committed
# data on any clone. A point half run resumes from its runs folder (dialmat ablate resumes).
# Robust accuracy is off: the rule reads SR alone, and pseudo_test's runs measure it.
#
#   bash benchmarks/scripts/budgets.sh [RUNS]     RUNS: the raw ablations (default results/budgets)
#   dialmat sweep docs/results/budgets           the table, and each method's budget when done
set -euo pipefail
cd "$(dirname "$0")/../.."
runs=${1:-results/budgets}
data=docs/results/budgets
bin=${DIALMAT_BIN:-.venv/bin}
common=(--preset decisive --split pseudo_valid --seeds 0,1,2,3 --jobs 2 --no-progress
    --set 'eval.robust_radii=[]')

point() {  # point NAME ABLATE-ARGS...: run one point unless its compact results are there
    local name=$1
    shift
    if [[ -f $data/$name/results.json ]]; then
        echo "$name: done (in $data)"
        return
    fi
    echo "$name: $(date -u +%H:%M:%S) starting"
    "$bin/dialmat" ablate "${common[@]}" "$@" --out "$runs/$name"
    mkdir -p "$data/$name"
    "$bin/dialmat" report "$runs/$name" --compact "$data/$name/results.json" > /dev/null
    cp "$runs/$name/results.md" "$data/$name/results.md"
    echo "$name: $(date -u +%H:%M:%S) done"
}

mat() {  # MAT and its two controls: eps and step_size are the budget too (the methods guide)
    point "$1-$3" --variants "$2" --set "policy.mat.options.budget=$3" \
        --set "policy.mat.eps=$3" --set "policy.mat.step_size=$3"
}

other() {
    point "$1-$3" --variants "$2" --set "policy.mat.options.budget=$3"
}

point no-mat --variants dialmat-no-mat
mat moment dialmat 0.003
for budget in 0.003 0.03 0.3; do
    [[ $budget == 0.003 ]] || mat moment dialmat $budget
    mat random dialmat-random $budget
    mat fgm dialmat-fgm $budget
    other freelb dialmat-freelb $budget
    other smart dialmat-smart $budget
    other r3f dialmat-r3f $budget
    other neftune dialmat-neftune $budget
    point "pgd-$budget" --variants dialmat --set policy.mat.method=pgd \
        --set "policy.mat.options.budget=$budget"
done
other r3f dialmat-r3f 0.0003
other smart dialmat-smart 3
