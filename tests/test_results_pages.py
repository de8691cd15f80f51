"""docs/RESULTS.md (a one-screen summary) and its table pages under docs/results/.

The experiment scripts write their tables with ``experiments/runner.write_results_section``; a
moved table must land on its page, the summary and the slot above it must survive a rewrite, and
every link must resolve.
"""

from __future__ import annotations

import re
import shutil
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXPERIMENTS = ROOT / "experiments"
SLOT = "Guided depth against the fills and the unguided network"


@pytest.fixture(scope="module")
def runner():
    sys.path.insert(0, str(EXPERIMENTS))
    try:
        import runner as module

        yield module
    finally:
        sys.path.remove(str(EXPERIMENTS))


def _pages() -> list[Path]:
    return [ROOT / "docs" / "RESULTS.md", *sorted((ROOT / "docs" / "results").glob("*.md"))]


def test_every_relative_link_resolves():
    for page in _pages():
        for target in re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", page.read_text()):
            if "://" in target:
                continue
            assert (page.parent / target).exists(), f"{page.relative_to(ROOT)}: broken link {target}"


def test_each_moved_table_is_a_section_of_its_page_only(runner):
    summary = (ROOT / "docs" / "RESULTS.md").read_text()
    assert f"## {SLOT}\n" in summary
    for title, page in runner.RESULT_PAGES.items():
        assert runner.results_page(title) == ROOT / "docs" / "results" / page
        assert f"## {title}\n" in (ROOT / "docs" / "results" / page).read_text()
        assert f"## {title}\n" not in summary
        assert f"](results/{page})" in summary  # linked from the summary
    assert runner.results_page(SLOT) == ROOT / "docs" / "RESULTS.md"


def test_the_summary_fits_on_one_screen():
    lines = (ROOT / "docs" / "RESULTS.md").read_text().splitlines()
    assert lines.index("## Protocol") <= 50
    assert lines.index(f"## {SLOT}") < lines.index("## Summary") < lines.index("## Protocol")


def test_write_results_section_routes_tables_to_their_pages(runner, tmp_path, monkeypatch):
    shutil.copytree(ROOT / "docs", tmp_path / "docs")
    monkeypatch.setattr(runner, "REPO", tmp_path)
    summary_path, table6 = tmp_path / "docs" / "RESULTS.md", tmp_path / "docs" / "results" / "table6.md"
    title6 = next(t for t, p in runner.RESULT_PAGES.items() if p == "table6.md")
    summary_before, table6_before = summary_path.read_text(), table6.read_text()

    runner.write_results_section(title6, "| row |\n|---|\n| new |")
    assert summary_path.read_text() == summary_before
    head = table6_before.split(f"## {title6}\n", 1)[0]
    assert table6.read_text() == f"{head}## {title6}\n\n| row |\n|---|\n| new |\n\n"  # the last section ends in a blank line

    runner.write_results_section(SLOT, "filled: 0.123")
    after = summary_path.read_text()
    start = summary_before.index(f"## {SLOT}\n")
    end = summary_before.index("## Summary\n")
    assert after == summary_before[:start] + f"## {SLOT}\n\nfilled: 0.123\n\n" + summary_before[end:]

    (tmp_path / "docs" / "results" / "table3.md").unlink()  # a missing page is created with a header
    title3 = next(t for t, p in runner.RESULT_PAGES.items() if p == "table3.md")
    runner.write_results_section(title3, "body")
    text = (tmp_path / "docs" / "results" / "table3.md").read_text()
    assert text.startswith("# Results: Table 3\n") and text.endswith(f"## {title3}\n\nbody\n\n")
    assert summary_path.read_text() == after


#: Words of working history, which the user-facing pages must not use.
HISTORY = re.compile(r"\bsessions?\b|\bissue \d|\bitem \d", re.IGNORECASE)


def test_the_pages_speak_of_results_not_of_working_history(runner):
    pages = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
    for page in pages:
        for lineno, line in enumerate(page.read_text().splitlines(), 1):
            assert not HISTORY.search(line), f"{page.relative_to(ROOT)}:{lineno}: {line.strip()}"
    # the texts the experiment scripts write into those pages, so that a re-run keeps them clean
    import density_sweep
    import pretrained

    texts = [density_sweep.SECTION, density_sweep.FULL_SECTION, density_sweep.SUMMARY, pretrained.NOTE, *runner.RESULT_PAGES]
    assert not [text for text in texts if HISTORY.search(text)]
