"""report.md and report.html, written together for every fleetloc report (`write_pages`).

Every report (replay, server log, `fleetloc report mrclam|tiers|dmls|homography|stereo`) renders
its own Markdown; this module is the one place that writes it and its HTML twin: one
self-contained file (the plots embedded as base64 PNG, the glossary of transports.glossary at the
end, appendix sections folded in <details>, no script, no external resource) that opens from
anywhere, a mail attachment included.

Why a converter of our own rather than a Markdown library: the Markdown is fleetloc's own output
in a small fixed subset (headings, pipe tables, bullet lists, image lines, paragraphs, fenced code,
inline code, bold and links), and the HTML needs what a generic converter does not do (embed the
images, fold the appendix, link a summary's per-run report.md to its report.html). Converting that
subset with the standard library's `html.escape` is ~150 lines; Python-Markdown would be a new
dependency of every install for it. A construct outside the subset shows as its escaped text, never
as broken markup.
"""

from __future__ import annotations

import base64
import html
import re
from pathlib import Path

from fleetloc.transports.glossary import glossary_markdown

#: h2 sections whose title starts with one of these are folded away (<details>), the rest are open
FOLDED = ("Appendix", "Glossary", "Details")
#: of those, the ones shown unfolded at first (the glossary, at the end of the page, is there to be read)
UNFOLDED = ("Glossary",)
#: a paragraph starting with this introduces the explanation of the table above it: it and the list
#: after it are set smaller, as a legend (transports.report_markdown writes them)
LEGEND = "Columns"
#: embedded image types and their MIME types
IMAGE_TYPES = {".png": "image/png", ".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".svg": "image/svg+xml"}

_CSS = """
body { font: 15px/1.45 system-ui, -apple-system, "Segoe UI", sans-serif; color: #1d2125; margin: 0 auto;
       max-width: 1200px; padding: 1.5em 2em 4em; background: #fff; }
h1 { font-size: 1.7em; border-bottom: 2px solid #d0d7de; padding-bottom: .3em; }
h2 { font-size: 1.3em; margin-top: 1.8em; border-bottom: 1px solid #d0d7de; padding-bottom: .2em; }
h3 { font-size: 1.1em; margin-top: 1.4em; }
code { font: .9em ui-monospace, Menlo, Consolas, monospace; background: #f3f4f6; padding: .1em .3em;
       border-radius: 3px; }
pre { background: #f3f4f6; padding: .8em; overflow-x: auto; }
pre code { background: none; padding: 0; }
.table { overflow-x: auto; margin: .8em 0; }
table { border-collapse: collapse; font-size: .92em; }
th, td { border: 1px solid #d0d7de; padding: .3em .6em; text-align: left; vertical-align: top; }
th { background: #f3f4f6; }
td.num { text-align: right; font-variant-numeric: tabular-nums; white-space: nowrap; }
tbody tr:nth-child(even) { background: #f8f9fa; }
figure { margin: 1em 0; }
img { max-width: 100%; height: auto; border: 1px solid #e5e7eb; vertical-align: top; }
details { margin: 1.6em 0; border: 1px solid #d0d7de; border-radius: 6px; padding: .4em 1em; }
details > summary { cursor: pointer; font-weight: 600; font-size: 1.15em; padding: .3em 0; }
.missing { color: #9a6700; }
.legend { color: #424a53; font-size: .88em; margin: .3em 0; }
ul.legend { margin-top: 0; }
"""

_NUMBER = re.compile(r"^[-+−]?(\d[\d,]*(\.\d+)?|\.\d+)( ?%| \(\d+\))?$|^—$|^-$")
_IMAGE_LINE = re.compile(r"^!\[([^\]]*)\]\(([^)\s]+)\)$")
_LINK = re.compile(r"(!?)\[([^\]]*)\]\(([^)\s]+)\)")
_BOLD = re.compile(r"\*\*(.+?)\*\*")


def write_pages(out_dir: str | Path, markdown: str, stem: str = "report", *, nees_points: int | None = None) -> Path:
    """Write `stem`.md (the Markdown as given) and `stem`.html (it rendered, the images it shows
    embedded from out_dir, the glossary at the end: `nees_points` adds the NEES band for that many
    points) into out_dir; the HTML's path. Call it after the plots are written."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{stem}.md").write_text(markdown)
    page = out / f"{stem}.html"
    page.write_text(render_html(markdown, out, nees_points=nees_points))
    return page


def render_html(markdown: str, base_dir: str | Path, *, nees_points: int | None = None) -> str:
    """The self-contained HTML page of a report's Markdown, its images read from base_dir."""
    base = Path(base_dir)
    body = _blocks((markdown.rstrip("\n") + "\n\n" + glossary_markdown(nees_points, heading="## Glossary")).split("\n"),
                   base)
    title = next((line[2:].strip() for line in markdown.split("\n") if line.startswith("# ")), "fleetloc report")
    return ("<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n"
            "<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\n"
            f"<title>{html.escape(title)}</title>\n<style>{_CSS}</style>\n</head>\n<body>\n"
            f"{body}\n</body>\n</html>\n")


def _inline(text: str, base: Path) -> str:
    """Inline Markdown -> HTML: `code` spans verbatim (escaped), then **bold**, ![images](file) and
    [links](url) in the rest; a local link to X.md goes to X.html when that exists beside it."""
    parts = text.split("`")
    if len(parts) % 2 == 0:  # an unpaired backtick: keep it as text
        parts[-2:] = ["`".join(parts[-2:])]
    out = []
    for k, part in enumerate(parts):
        if k % 2:
            out.append(f"<code>{html.escape(part)}</code>")
            continue
        s = _BOLD.sub(r"<strong>\1</strong>", html.escape(part, quote=False))
        out.append(_LINK.sub(lambda m: _image(m.group(2), m.group(3), base) if m.group(1)
                             else f'<a href="{html.escape(_href(m.group(3), base))}">{m.group(2)}</a>', s))
    return "".join(out)


def _href(url: str, base: Path) -> str:
    """A link target: a local .md whose .html twin exists beside it becomes that .html."""
    if "://" not in url and url.endswith(".md") and (base / url).with_suffix(".html").exists():
        return url[:-3] + ".html"
    return url


def _slug(title: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", title.lower()).strip("-") or "section"


def _cells(line: str) -> list[str]:
    """The cells of a pipe-table row (`\\|` is a literal bar)."""
    inner = line.strip()
    inner = inner[1:] if inner.startswith("|") else inner
    inner = inner[:-1] if inner.endswith("|") and not inner.endswith("\\|") else inner
    return [c.strip().replace("\\|", "|") for c in re.split(r"(?<!\\)\|", inner)]


def _table(rows: list[str], base: Path) -> str:
    head, body = _cells(rows[0]), [_cells(r) for r in rows[2:]]
    th = "".join(f"<th>{_inline(c, base)}</th>" for c in head)
    trs = []
    for cells in body:
        tds = "".join(f"<td class=\"num\">{_inline(c, base)}</td>" if _NUMBER.match(c)
                      else f"<td>{_inline(c, base)}</td>" for c in cells)
        trs.append(f"<tr>{tds}</tr>")
    return f"<div class=\"table\"><table><thead><tr>{th}</tr></thead><tbody>{''.join(trs)}</tbody></table></div>"


def _list(items: list[tuple[int, str]], base: Path) -> str:
    """Nested <ul> from (indent, text) items; deeper indents nest under the item before them."""
    out, depth_stack = [], []
    for indent, text in items:
        while depth_stack and indent < depth_stack[-1]:
            out.append("</li></ul>")
            depth_stack.pop()
        if depth_stack and indent == depth_stack[-1]:
            out.append("</li>")
        else:
            out.append("<ul>")
            depth_stack.append(indent)
        out.append(f"<li>{_inline(text, base)}")
    out.append("</li></ul>" * len(depth_stack))
    return "".join(out)


def _image(alt: str, src: str, base: Path) -> str:
    """An <img> with the file embedded as a data URI (a note when it is missing or not an image);
    `alt` arrives escaped."""
    path = base / html.unescape(src)
    mime = IMAGE_TYPES.get(path.suffix.lower())
    if mime is None or not path.is_file():
        return f"<span class=\"missing\">({src}: not written)</span>"
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    return f"<img alt=\"{alt}\" src=\"data:{mime};base64,{data}\">"


def _figure(alt: str, src: str, base: Path) -> str:
    """An image on a line of its own, as a figure (the Markdown's own caption follows it)."""
    return f"<figure>{_image(html.escape(alt), html.escape(src), base)}</figure>"


def _blocks(lines: list[str], base: Path) -> str:
    """Block-level Markdown -> HTML; FOLDED h2 sections (up to the next h1/h2) go into <details>."""
    out: list[str] = []
    para: list[str] = []
    folded = False
    i = 0

    def flush() -> None:
        if para:
            legend = ' class="legend"' if para[0].startswith(LEGEND) else ""
            out.append(f"<p{legend}>{_inline(' '.join(para), base)}</p>")
            para.clear()

    while i < len(lines):
        line = lines[i]
        heading = re.match(r"^(#{1,4}) (.*)$", line)
        if heading:
            flush()
            level, title = len(heading.group(1)), heading.group(2).strip()
            if level <= 2 and folded:
                out.append("</details>")
                folded = False
            if level == 2 and title.startswith(FOLDED):
                shown = " open" if title.startswith(UNFOLDED) else ""
                out.append(f"<details id=\"{_slug(title)}\"{shown}><summary>{_inline(title, base)}</summary>")
                folded = True
            else:
                out.append(f"<h{level} id=\"{_slug(title)}\">{_inline(title, base)}</h{level}>")
            i += 1
        elif line.startswith("```"):
            flush()
            end = next((j for j in range(i + 1, len(lines)) if lines[j].startswith("```")), len(lines))
            out.append(f"<pre><code>{html.escape(chr(10).join(lines[i + 1:end]))}</code></pre>")
            i = end + 1
        elif line.lstrip().startswith("|") and i + 1 < len(lines) and re.match(r"^\s*\|?\s*:?-{3,}", lines[i + 1]):
            flush()
            end = next((j for j in range(i, len(lines)) if not lines[j].lstrip().startswith("|")), len(lines))
            out.append(_table(lines[i:end], base))
            i = end
        elif re.match(r"^\s*- ", line):
            flush()
            items = []
            while i < len(lines) and re.match(r"^\s*- ", lines[i]):
                items.append((len(lines[i]) - len(lines[i].lstrip()), lines[i].lstrip()[2:]))
                i += 1
            listed = _list(items, base)
            if out and out[-1].startswith('<p class="legend">'):  # the legend's list
                listed = listed.replace("<ul>", '<ul class="legend">', 1)
            out.append(listed)
        elif _IMAGE_LINE.match(line.strip()):
            flush()
            alt, src = _IMAGE_LINE.match(line.strip()).groups()
            out.append(_figure(alt, src, base))
            i += 1
        elif not line.strip():
            flush()
            i += 1
        else:
            para.append(line.strip())
            i += 1
    flush()
    if folded:
        out.append("</details>")
    return "\n".join(out)
