"""What an ablation leaves and how it is read:

- `store`: `results.json` in its full and compact forms;
- `estimates`: each arm's means and intervals, the paired comparisons, the metrics' names;
- `report`: the tables and CSVs (and `render`, every output beside results.json);
- `plots`: the same as pictures;
- `pages`: the generated results pages of the docs;
- `sweep`: a budget sweep, its choices and its frontier.
"""
