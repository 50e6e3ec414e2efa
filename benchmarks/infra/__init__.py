"""What every command and kind of run leans on, below them all:

- `lock`: one command per folder at a time;
- `orphans`: workers that die with the command that started them;
- `tracking`: MLflow or TensorBoard as runs train;
- `console`: the one-line progress and warnings a command prints;
- `folders`: output paths checked before any work, and the versions a run records.
"""
