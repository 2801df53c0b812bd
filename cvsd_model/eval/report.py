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
