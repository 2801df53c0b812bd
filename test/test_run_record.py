"""A benchmark's record of what it ran on: results written by an earlier bench of a chain
(docs/, bench/results/) leave the code clean; any other tracked change marks it dirty."""

import subprocess
from pathlib import Path

from cvsd_model.eval.report import code_dirty, run_record


def _git(repo: Path, *args: str) -> None:
    subprocess.run(["git", "-C", str(repo), *args], check=True, capture_output=True)


def _repo(tmp_path: Path) -> Path:
    for name in ("docs/benchmarks.md", "bench/results/node.json", "cvsd_model/verify.py"):
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text("first\n")
    _git(tmp_path, "init", "-q")
    _git(tmp_path, "add", ".")
    _git(tmp_path, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "-m", "first")
    return tmp_path


def test_results_of_an_earlier_bench_leave_the_code_clean(tmp_path):
    repo = _repo(tmp_path)
    (repo / "docs/benchmarks.md").write_text("a new section\n")
    (repo / "bench/results/node.json").write_text("{}\n")
    (repo / "untracked.py").write_text("x = 1\n")
    assert not code_dirty(repo)
    record = run_record("bench/x.py", repo)
    assert record["dirty"] is False and len(record["commit"]) >= 7


def test_a_changed_source_file_marks_the_run_dirty(tmp_path):
    repo = _repo(tmp_path)
    (repo / "cvsd_model/verify.py").write_text("changed\n")
    assert code_dirty(repo)
    assert run_record("bench/x.py", repo)["dirty"] is True
