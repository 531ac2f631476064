"""Every figure the README quotes from a measurement says when and with which command it was made (issue 24.8).

A figure is a number with a unit of time or size in the README's prose (code blocks and inline code are commands
and messages, not figures; percentages are left out, the README's are definitions, "95% intervals", and its
measured success rates sit beside a time). The paragraph (or list item) that quotes one must carry a date
(YYYY-MM-DD) and, in backticks, the command that made it (`make ...`, `omp-bench ...`, `python ...`), or point to
the docs/results.md section that has both.
"""
import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"

FIGURE = re.compile(r"(?<![\w.])\d+(?:\.\d+)?\s?(?:ms|s|min|minutes|hours|h|KB|MB|GB|TB|KiB|MiB|GiB)(?![\w])")
DATE = re.compile(r"\b20\d\d-\d\d-\d\d\b")
COMMAND = re.compile(r"`(?:make|omp-bench|python)\b[^`]*`")


def paragraphs(text: str) -> list[str]:
    """Prose blocks: fenced code dropped, split at blank lines and at list items."""
    prose = re.sub(r"```.*?```", "", text, flags=re.S)
    blocks = []
    for block in re.split(r"\n\s*\n", prose):
        blocks += [b for b in re.split(r"\n(?=\s*[-*] |\s*\d+\. )", block) if b.strip()]
    return blocks


def figures(block: str) -> list[str]:
    return FIGURE.findall(re.sub(r"`[^`]*`", "", block))


def unsourced(text: str) -> list[str]:
    return [f"{figures(b)} in: {b.strip()[:100]}..." for b in paragraphs(text)
            if figures(b) and not ((DATE.search(b) and COMMAND.search(b)) or "docs/results.md" in b)]


def test_every_figure_in_the_readme_carries_its_date_and_command():
    assert unsourced(README.read_text()) == []


def test_the_check_finds_a_figure_without_its_date_or_command():
    assert unsourced("A step takes about 10 s on a 2-core CPU.\n") != []
    assert unsourced("A step takes about 10 s (2026-12-16).\n") != []
    assert unsourced("A step takes 10 s (`omp-bench bench train-step`, 2026-12-16).\n") == []
    assert unsourced("A step takes 10 s (docs/results.md).\n") == []
    assert unsourced("```\nomp-bench run  # 10 s\n```\nthe message says `13.4 MB free`\n") == []
