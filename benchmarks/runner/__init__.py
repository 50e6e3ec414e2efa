"""The ablation runner, the same for every kind of run: the ablation itself (`ablate`: its
folder, resume, results.json as runs finish) and where each arm x seed runs (`launchers`: a
process of its own here, or a Ray task). What a run is comes from its kind (`benchmarks.kinds`);
what keeps runs safe (locks, orphaned workers, tracking, the console) is `benchmarks.infra`.
"""
