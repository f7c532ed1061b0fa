"""report.html: a real replay's report rendered in headless Chromium loads without a console error,
with every image decoded, and its screenshot is a page of text and plots, not a blank one; the
converter's subset (tables, folded appendix, links to the .html twins) on small inputs.

Chromium is the Debian package `chromium`; without it the browser tests fail (they never skip: a
report nobody has seen rendered is what they are there to catch).
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from fleetloc.transports.glossary import glossary_markdown
from fleetloc.transports.report_html import render_html, write_pages

#: the page's own console must stay silent; the probe's one line reports the images and errors
PROBE = """<script>
const fleetlocErrors = [];
window.addEventListener("error", e => fleetlocErrors.push(e.message || (e.target && e.target.tagName)), true);
window.addEventListener("load", () => {
  const imgs = Array.from(document.images);
  const broken = imgs.filter(i => !(i.complete && i.naturalWidth > 0)).length;
  console.log(`fleetloc-probe images=${imgs.length} broken=${broken} errors=${fleetlocErrors.length}`);
});
</script>"""
CONSOLE = re.compile(r":CONSOLE[^\]]*\] (.*)")
BROWSER_TIMEOUT_S = 90


def _chromium() -> str:
    found = shutil.which("chromium") or shutil.which("chromium-browser")
    if found is None:
        pytest.fail("Chromium not found: install the Debian package (apt-get install -y chromium)", pytrace=False)
    return found


def _browse(page: Path, shot: Path, tmp_path: Path) -> list[str]:
    """Load `page` in headless Chromium, screenshot it to `shot` (1280 x 2000); its console lines."""
    env = {**os.environ, "DBUS_SESSION_BUS_ADDRESS": "disabled:"}  # no session bus here: skip its timeouts
    done = subprocess.run(
        [_chromium(), "--headless", "--disable-gpu", "--no-sandbox", "--no-first-run", "--hide-scrollbars",
         f"--user-data-dir={tmp_path / 'chromium-profile'}", "--enable-logging=stderr", "--v=0",
         f"--screenshot={shot}", "--window-size=1280,2000", page.resolve().as_uri()],
        capture_output=True, text=True, timeout=BROWSER_TIMEOUT_S, env=env)
    assert shot.is_file(), f"chromium wrote no screenshot (exit {done.returncode}): {done.stderr[-2000:]}"
    return [m.group(1) for m in map(CONSOLE.search, done.stderr.splitlines()) if m]


def _assert_not_blank(shot: Path) -> None:
    """A page of text and figures: not one colour, dark ink on many separate rows (lines of text)."""
    import cv2

    grey = cv2.imread(str(shot), cv2.IMREAD_GRAYSCALE)
    assert grey is not None and grey.shape == (2000, 1280), shot
    assert grey.std() > 20, f"{shot}: nearly one colour (std {grey.std():.1f})"
    ink = grey < 128
    assert 0.01 < ink.mean() < 0.5, f"{shot}: {ink.mean():.1%} dark pixels is not a page of text"
    inked_rows = ink.any(axis=1)
    line_starts = int(np.count_nonzero(inked_rows[1:] & ~inked_rows[:-1]))
    assert line_starts > 40, f"{shot}: only {line_starts} separate lines of ink"
    assert ink[:200].mean() > 0.002, f"{shot}: no title at the top"


@pytest.fixture(scope="module")
def replay_report(tmp_path_factory) -> Path:
    """A real report: the first 30 s of the embedded MRCLAM sample, every default method."""
    from fleetloc.tools.replay_cmd import replay_and_report

    out = tmp_path_factory.mktemp("report")
    replay_and_report("sample:mrclam6", "relative", ("isam2", "batch", "ekf", "deadreckoning"), str(out),
                      time_limit_s=30.0, progress=False)
    return out


def test_a_replay_report_html_renders_with_no_console_error_and_is_not_blank(replay_report, tmp_path) -> None:
    page = replay_report / "report.html"
    text = page.read_text()
    assert not re.search(r"""(src|href)=["']?(https?:|//)""", text), "report.html must load nothing from the net"
    assert "<script" not in text

    shot = tmp_path / "report.png"
    console = _browse(page, shot, tmp_path)
    assert console == [], f"report.html logged to the console: {console}"
    _assert_not_blank(shot)

    probe = tmp_path / "probe.html"
    probe.write_text(text.replace("<head>", "<head>\n" + PROBE, 1))
    lines = _browse(probe, tmp_path / "probe.png", tmp_path)
    assert len(lines) == 1, lines
    assert re.match(r'"fleetloc-probe images=3 broken=0 errors=0"', lines[0]), lines[0]


def test_the_html_has_the_reports_tables_its_plots_and_the_glossary(replay_report) -> None:
    text = (replay_report / "report.html").read_text()
    md = (replay_report / "report.md").read_text()
    assert text.count("<table>") == sum(line.startswith("|---") for line in md.splitlines()) >= 3
    assert text.count('src="data:image/png;base64,') == 3
    assert '<details id="glossary" open>' in text and "NEES" in text
    assert '<details id="appendix-counters-and-data">' in text  # the internal counters, folded
    assert re.search(r"band \d\.\d\d\.\.\d\.\d\d if they were independent", text), "the run's NEES band"
    for number in re.findall(r"\| (\d+\.\d{3}) \|", md)[:20]:  # the numbers are the Markdown's
        assert number in text


def test_a_summary_links_each_run_to_its_html_report(replay_report, tmp_path) -> None:
    import json

    from fleetloc.transports.summary import write_summary

    run = tmp_path / "relative-clean"
    shutil.copytree(replay_report, run)
    metrics = {name: {k: m.get(k) for k in ("ate_rmse_m", "pairwise_rmse_m", "nees", "heading_rmse_deg",
                                            "heading_bias_deg", "heading_bias_range_deg", "coverage")}
               for name, m in json.loads((run / "report.json").read_text())["methods"].items()}
    write_summary(tmp_path, "sample:mrclam6", "correlated", 0.1, (1,), {"relative/clean": metrics,
                                                                      "relative/outliers": metrics})
    text = (tmp_path / "summary.html").read_text()
    assert 'href="relative-clean/report.html"' in text  # it exists
    assert 'href="relative-outliers/report.md"' in text  # it does not: the link stays as written
    assert (tmp_path / "summary.md").read_text().startswith("# fleetloc report mrclam")


def test_the_converter_folds_the_appendix_and_escapes_everything(tmp_path) -> None:
    md = "\n".join(["# t <x>", "", "| a | b |", "|---|---:|", "| `x|y` | 1.5 |", "", "- one", "  - two",
                    "- three", "", "## Appendix: counters", "", "text **bold** [l](nowhere.md)", "",
                    "## Next", "", "![p](missing.png)", "", "```", "<raw>", "```"])
    page = write_pages(tmp_path, md, stem="t")
    assert (tmp_path / "t.md").read_text() == md
    text = page.read_text()
    assert "<title>t &lt;x&gt;</title>" in text and "<raw>" not in text and "&lt;raw&gt;" in text
    assert '<td class="num">1.5</td>' in text
    assert "<ul><li>one<ul><li>two</li></ul></li><li>three</li></ul>" in text
    assert '<details id="appendix-counters"><summary>Appendix: counters</summary>' in text
    folded = text.split("<summary>Appendix: counters</summary>")[1].split("</details>")[0]
    assert "<strong>bold</strong>" in folded and 'href="nowhere.md"' in folded and "Next" not in folded
    assert "missing.png: not written" in text


def test_docs_glossary_is_the_one_report_html_embeds() -> None:
    docs = Path(__file__).resolve().parents[2] / "docs" / "glossary.md"
    assert docs.read_text() == glossary_markdown(), "regenerate: python -m fleetloc.transports.glossary > docs/glossary.md"
    assert "Glossary" in render_html("# r", ".")
