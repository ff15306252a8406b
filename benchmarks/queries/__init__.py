"""`make bench-queries` (benchmarks/bench_queries.py, the entry point and its `--help`), by job:

- paths: where the results and the docs pages are (ROOT, RESULTS, QUERIES_PAGE, METHODS_PAGE),
  read at call time as `paths.RESULTS`, so that setting one (a test's tmp_path) reaches every module;
- runner: the parts' constants, a run (Run), the plan, training the runs (execute, run_all) and
  what a finished run keeps, where running runs stand, the status table;
- curves: a finished run's results (its evaluation curve, final score, mechanism columns) and
  the results' CSV tables;
- stats: intervals, the probability of improvement, paired differences, the sign-flip test,
  Holm's correction, rank correlation;
- compare: the comparisons finished runs are aggregated into, one results table each;
- plots: the figures;
- report: the Markdown tables and writing them into docs/benchmarks/.
"""

import sys
from pathlib import Path

# the repository's root, for the launcher and the trainer (this folder's parent is on the path
# when a benchmark runs as a script)
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
