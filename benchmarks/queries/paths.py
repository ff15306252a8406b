"""Where bench-queries keeps its results and writes its tables: read at call time (`paths.RESULTS`),
never imported by value, so that setting one here (a test's tmp_path) reaches every module."""

from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
RESULTS = ROOT / "benchmarks" / "results" / "queries"
# the pages the tables are written into (between their marker lines), by `--readme`
QUERIES_PAGE = ROOT / "docs" / "benchmarks" / "queries.md"
METHODS_PAGE = ROOT / "docs" / "benchmarks" / "methods.md"
