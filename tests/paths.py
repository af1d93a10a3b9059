"""Where the suite's files are, for tests at any depth of the folders that mirror the packages."""

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]  # the repository
DATA = ROOT / "tests" / "data"  # the excerpts of shared data the tests read (tests/data/SOURCES.md)
EXAMPLES = ROOT / "examples"
