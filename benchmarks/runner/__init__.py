"""The ablation runner: every arm x seed a run, whatever its kind, and what keeps the runs safe.

- `ablate`: the ablation (its folder, resume, the results as runs finish);
- `lock`: one command per folder at a time;
- `orphans`: workers that die with the ablation that started them;
- `tracking`: MLflow or TensorBoard as runs train;
- `console`: the one-line progress and warnings a command prints;
- `folders`: an output path checked before any work.

The launchers that run each arm x seed (in processes here, or as Ray tasks) are
`benchmarks.launchers`; what a run is comes from its kind (`benchmarks.kinds`).
"""
