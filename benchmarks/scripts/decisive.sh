#!/usr/bin/env bash
# The decisive test (docs/guides/ablation.md): the decisive preset's arms, each at the budget
# the sweep chose for it (benchmarks/presets.py, ARMS), 10 seeds on pseudo_test, read once.
#
# Each arm is one ablation (the runs are independent, so this is `dialmat ablate --preset
# decisive` cut along its arms): once its 10 runs finish, it is compacted into
# docs/results/decisive/<arm>/ (committed, beside the table the runner printed and its log, the
# runs' durations), and an arm already there is skipped, so the test resumes from committed data
# on any clone. An arm half run resumes from its runs folder (dialmat ablate resumes). The page
# pairs every arm with the references on the same seeds and episodes.
#
#   bash benchmarks/scripts/decisive.sh [RUNS]   RUNS: the raw ablations (default results/decisive)
set -euo pipefail
cd "$(dirname "$0")/../.."
runs=${1:-results/decisive}
data=docs/results/decisive
bin=${DIALMAT_BIN:-.venv/bin}
arms=(dialmat-no-mat dialmat-random baseline dialmat dialmat-fgm dialmat-mat-text
    dialmat-freelb dialmat-smart dialmat-r3f dialmat-neftune)

for arm in "${arms[@]}"; do
    if [[ -f $data/$arm/results.json ]]; then
        echo "$arm: done (in $data)"
        continue
    fi
    echo "$arm: $(date -u +%H:%M:%S) starting"
    mkdir -p "$runs"
    "$bin/dialmat" ablate --preset decisive --variants "$arm" --jobs 2 --no-progress \
        --out "$runs/$arm" | tee "$runs/$arm.log"
    mkdir -p "$data/$arm"
    "$bin/dialmat" report "$runs/$arm" --compact "$data/$arm/results.json" > /dev/null
    cp "$runs/$arm/results.md" "$data/$arm/results.md"
    cp "$runs/$arm.log" "$data/$arm/ablate.log"
    echo "$arm: $(date -u +%H:%M:%S) done"
done
with=()
for arm in "${arms[@]:1}"; do with+=(--with "$data/$arm"); done
"$bin/dialmat" report "$data/dialmat-no-mat" "${with[@]}" \
    --compare-to dialmat-no-mat,dialmat-random \
    --page docs/results/decisive.md --notes docs/results/decisive.notes.md
