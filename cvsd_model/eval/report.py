"""docs/benchmarks.md upkeep: each benchmark owns one marked section and rewrites only it."""
from __future__ import annotations

from pathlib import Path


def write_markdown_section(path: Path, key: str, title: str, body: str) -> None:
    """Replace the text between `<!-- key:start -->` and `<!-- key:end -->` in `path` with `body`;
    append a `## title` section holding the markers when the file or the section is missing."""
    start, end = f"<!-- {key}:start -->", f"<!-- {key}:end -->"
    block = f"{start}\n{body}\n{end}"
    path = Path(path)
    if path.is_file():
        text = path.read_text()
        if start in text and end in text:
            head, rest = text.split(start, 1)
            _, tail = rest.split(end, 1)
            text = head + block + tail
        else:
            text = text.rstrip("\n") + f"\n\n## {title}\n\n" + block + "\n"
    else:
        text = f"# Benchmarks\n\n## {title}\n\n" + block + "\n"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)


# The instruction sets that change CPU timings here by up to 3x (bf16 matmuls, AMX tiles).
CPU_FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx_bf16")
CPU_FLAGS_CHECKED = " / ".join(CPU_FLAGS)


def cpu_flags() -> list[str]:
    """Which of avx2 / avx512f / avx512_bf16 / amx_bf16 this CPU lists (timings differ by them)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return []
    flags: set[str] = set()
    for line in text.splitlines():
        if line.startswith("flags"):
            flags |= set(line.split(":", 1)[1].split())
    return [f for f in CPU_FLAGS if f in flags]


# What benchmarks write: a tree that differs only here still runs the committed code, so the
# results of one bench in a chain do not mark the next one's run "with uncommitted changes".
RESULT_PATHS = ("docs", "bench/results")


def code_dirty(repo: Path) -> bool:
    """Whether tracked files other than benchmark results (RESULT_PATHS) differ from HEAD."""
    import subprocess

    excluded = [f":(exclude){path}" for path in RESULT_PATHS]
    status = subprocess.run(["git", "-C", str(repo), "status", "--porcelain", "--untracked-files=no", "--", ".",
                             *excluded], capture_output=True, text=True)
    return bool(status.stdout.strip())


def run_record(command: str, repo: Path) -> dict:
    """What a benchmark ran on: date, machine, CPU flags, load average, the command, the commit
    (and whether the tree had changes)."""
    import datetime
    import os
    import platform
    import subprocess

    def git(*args: str) -> str:
        return subprocess.run(["git", "-C", str(repo), *args], capture_output=True, text=True).stdout.strip()

    return {"date": datetime.date.today().isoformat(),
            "machine": f"{platform.machine()}, {os.cpu_count()} CPU threads, no GPU used",
            "cpu_flags": cpu_flags(), "load_average": os.getloadavg()[0], "command": command,
            "commit": git("rev-parse", "--short", "HEAD"), "dirty": code_dirty(repo)}
