"""The documentation site (docs/, mkdocs.yml): every command line in it runs, the site builds with
warnings as errors, and every section of the README it replaced has a home.

The convention (docs/contributing.md, "Commands in the docs"): a command is a line that starts with
``$ `` in a ```` ```console ```` block (a line ending in ``\\`` continues it); the lines without a prompt are
what it prints, shown, not compared.  The commands run for real with bash, in the pages' order
(mkdocs.yml's nav) and one folder for all (the tour builds on what earlier commands wrote), in which
``tests`` is the repository's tests/ (for tests/data).  An HTML comment on the line before a block
says more (GitHub and MkDocs both hide it):

- ``<!-- test: file NAME -->`` before any block: its text is written to NAME first (a sequence file
  or a [log] table the next commands read);
- ``<!-- test: exit N -->`` before a console block: each of its commands must exit N (a refusal);
- ``<!-- test: norun: REASON -->`` before a console block: not run (the set-up, a viewer window, a
  server that runs until Ctrl-C); counted, and there must stay fewer than a handful.

Synopses (``kfcal plan SEQUENCE [--rate HZ]``) and printed output go in ```` ```text ```` blocks; a shell
command in a block of any other kind is refused here, so that no command escapes the run.
"""
import os
import re
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
MAX_NORUN = 5  # the two set-up commands, a viewer window, `mkdocs serve`, the screenshots (Chromium, minutes)
MARK = re.compile(r"<!--\s*test:\s*(file|exit|norun)\s*:?\s*(.*?)\s*-->")
FENCE = re.compile(r"^(`{3,})\s*([\w-]*)")


@dataclass
class Step:
    page: str
    line: int  # 1-based, of the command's first line
    kind: str  # "run", "norun" or "file"
    text: str  # the command, or the file's content
    name: str = ""  # the file's name
    exit: int = 0


def pages() -> list[str]:
    """docs/ pages in the nav's order (mkdocs.yml, read as text: the test needs no YAML parser)."""
    nav = (ROOT / "mkdocs.yml").read_text().split("\nnav:\n", 1)[1]
    return re.findall(r"^\s*-\s*(?:[^:\n]+:\s*)?(\S+\.md)\s*$", nav, flags=re.M)


def blocks(page: str):
    """(first line, language, marker, lines) of each fenced block of a page."""
    lines = (DOCS / page).read_text().splitlines()
    i = 0
    while i < len(lines):
        m = FENCE.match(lines[i].strip())
        if not m:
            i += 1
            continue
        fence, lang = m.group(1), m.group(2)
        prev = next((lines[j].strip() for j in range(i - 1, -1, -1) if lines[j].strip()), "")
        mark = MARK.fullmatch(prev)
        j = i + 1
        while j < len(lines) and not lines[j].strip().startswith(fence):
            j += 1
        yield i + 2, lang, mark, lines[i + 1:j]
        i = j + 1


def steps() -> list[Step]:
    out = []
    for page in pages():
        for first, lang, mark, body in blocks(page):
            kind, arg = (mark.group(1), mark.group(2)) if mark else ("", "")
            if kind == "file":
                out.append(Step(page, first, "file", "\n".join(body) + "\n", name=arg))
                continue
            if lang != "console":
                shellish = [s for s in body if re.match(r"\s*(\$ |kfcal |python -m |pip )", s)]
                assert not (lang in ("", "sh", "bash", "shell") and shellish), \
                    f"docs/{page}:{first}: commands in a ```{lang} block: make it ```console (or ```text for a synopsis)"
                continue
            cmd, start = None, 0
            for k, s in enumerate(body):
                if cmd is not None:
                    cmd += "\n" + s
                elif s.startswith("$ "):
                    cmd, start = s[2:], first + k
                if cmd is not None and not cmd.endswith("\\"):
                    out.append(Step(page, start, "norun" if kind == "norun" else "run", cmd,
                                    exit=int(arg) if kind == "exit" else 0))
                    cmd = None
            assert cmd is None, f"docs/{page}: a command continued past its block's end"
    return out


def test_few_commands_are_marked_not_to_run():
    # every page is in the nav (a page outside it would have its commands skipped)
    assert sorted(pages()) == sorted(str(p.relative_to(DOCS)) for p in DOCS.rglob("*.md"))
    s = steps()
    norun = [f"docs/{x.page}:{x.line}: {x.text}" for x in s if x.kind == "norun"]
    assert len([x for x in s if x.kind == "run"]) >= 25  # the tour and every page's examples
    assert len(norun) <= MAX_NORUN, "\n".join(norun)


def test_every_command_line_in_the_docs_runs(tmp_path):
    """Each command for real, in page order, in one folder; the first failure names its page and line."""
    (tmp_path / "tests").symlink_to(ROOT / "tests")
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}")
    for var in ("DISPLAY", "WAYLAND_DISPLAY"):  # no command may open a window
        env.pop(var, None)
    took = []
    for st in steps():
        if st.kind == "file":
            (tmp_path / st.name).write_text(st.text)
        elif st.kind == "run":
            t0 = time.perf_counter()
            p = subprocess.run(["bash", "-c", st.text], cwd=tmp_path, env=env, capture_output=True, text=True,
                               timeout=300, stdin=subprocess.DEVNULL)
            took.append((time.perf_counter() - t0, f"docs/{st.page}:{st.line}"))
            assert p.returncode == st.exit, (f"docs/{st.page}:{st.line}: `{st.text}` exited {p.returncode}, "
                                             f"not {st.exit}:\n{p.stdout[-3000:]}\n{p.stderr[-3000:]}")
            if st.exit == 2:  # a refusal is one line naming what is wrong (the project's rule), no traceback
                assert len(p.stderr.strip().splitlines()) == 1 and "Traceback" not in p.stderr, p.stderr
    print("\nslowest:", ", ".join(f"{w} {t:.1f} s" for t, w in sorted(took, reverse=True)[:6]))


def test_the_site_builds_with_warnings_as_errors(tmp_path):
    """mkdocs build --strict: a broken link, anchor or API reference, or a docstring that no longer
    parses, fails it (CI installs the docs extra; without it this is skipped)."""
    pytest.importorskip("mkdocs", reason="the docs extra is not installed (pip install -e '.[docs]')")
    pytest.importorskip("mkdocstrings", reason="the docs extra is not installed (pip install -e '.[docs]')")
    p = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path / "site")],
                       cwd=ROOT, capture_output=True, text=True, timeout=300,
                       env=dict(os.environ, NO_MKDOCS_2_WARNING="1"))
    assert p.returncode == 0, p.stdout + p.stderr
    for page in pages():  # every page of the nav was built
        html = tmp_path / "site" / (page[:-8] + "index.html" if page.endswith("index.md") else page[:-3] + "/index.html")
        assert html.exists(), html
    assert "doc doc-object" in (tmp_path / "site" / "api" / "library" / "index.html").read_text()


def test_the_example_formats_are_the_simulators():
    """The PSINS and vendor [log] tables of docs/your-log.md are the ones the simulator writes those
    units' logs by (kfcal.sequences.simulate.EXAMPLE_FORMATS, which tests/test_formats.py calibrates)."""
    import tomllib

    from kfcal.sequences.simulate import EXAMPLE_FORMATS

    files = {st.name: st.text for st in steps() if st.kind == "file" and st.page == "your-log.md"}
    for kind in ("psins", "vendor"):
        assert tomllib.loads(files[f"{kind}.toml"]) == tomllib.loads(EXAMPLE_FORMATS[kind]), kind


def _headings(text: str) -> list[str]:
    """The headings of a markdown text, outside fenced blocks (a TOML comment is no heading)."""
    out, fence = [], None
    for s in text.splitlines():
        m = FENCE.match(s.strip())
        if m and (fence is None or s.strip().startswith(fence)):
            fence = None if fence else m.group(1)
            continue
        if fence is None and re.match(r"#{1,6} ", s):
            out.append(s.lstrip("#").strip())
    return out


def test_every_section_of_the_old_readme_has_a_home():
    """tests/data/readme-sections.txt: each heading of the README before it became the front page, and
    the page that holds that section now; the heading must be a heading there."""
    rows = [r.split("\t") for r in (ROOT / "tests/data/readme-sections.txt").read_text().splitlines()
            if r and not r.startswith("#")]
    assert len(rows) == 25
    for heading, home in rows:
        assert heading in _headings((ROOT / home).read_text()), f"{heading!r} is not a heading of {home}"


def test_the_pictures_are_the_ones_in_viz():
    """docs/img/ holds copies of viz/'s pictures (the site can only show files inside docs/): after
    `python -m kfcal.viz.screenshot viz` remakes them, copy them there (docs/contributing.md)."""
    for png in (ROOT / "viz").glob("*.png"):
        assert (DOCS / "img" / png.name).read_bytes() == png.read_bytes(), f"docs/img/{png.name} is not viz/{png.name}"
