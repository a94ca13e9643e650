"""The documentation site builds with warnings as errors, links nowhere broken, and renders.

- ``mkdocs build --strict`` of ``mkdocs.yml`` into a temporary folder (mkdocs itself checks
  the links between Markdown pages and their anchors; a docstring mkdocstrings cannot parse,
  a broken cross-reference or a page outside the nav fails the build);
- every internal ``href``/``src`` of every built HTML page must name a file of the site, and
  every ``#fragment`` an ``id`` of the page it points to (this covers what the Markdown
  check cannot: the generated API and YAML reference pages, the theme's own links);
- a few pages rendered by headless Chromium: a non-empty body, the navigation, the title.

Chromium comes from Debian (``apt-get install chromium``; ``.ci/run`` installs it). Without
it the rendering test skips, except in CI (``CI=true``), where it fails: the check must not
vanish silently.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
from html.parser import HTMLParser
from pathlib import Path
from urllib.parse import unquote, urlsplit

import pytest

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "mkdocs.yml"
IN_CI = os.environ.get("CI", "").lower() == "true"

#: Pages rendered in the browser, with a text each must show.
RENDERED = {
    "index.html": "Event-triggered safety filters",
    "tutorial/paper.html": "The paper experiment",
    "reference/yaml.html": "triggers: superset",
    "reference/api/triggers.html": "SelfTriggered",
    "paper/report.html": "Against periodic resampling",
}


def _require(module: str) -> None:
    try:
        __import__(module)
    except ImportError:
        if IN_CI:
            pytest.fail(f"{module} is not installed: pip install -e '.[dev]' installs it")
        pytest.skip(f"{module} not installed (pip install -e '.[docs]')")


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Path:
    _require("mkdocs")
    _require("mkdocstrings")
    _require("material")
    out = tmp_path_factory.mktemp("site")
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    cmd = [sys.executable, "-m", "mkdocs", "build", "--strict", "--clean"]
    cmd += ["--config-file", str(CONFIG), "--site-dir", str(out)]
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, f"mkdocs build --strict failed:\n{log}"
    assert "WARNING" not in log, log
    return out


class _Page(HTMLParser):
    """The ids of a page and the links it makes."""

    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.ids: set[str] = set()
        self.links: list[str] = []
        self.assets: list[str] = []  # what the browser loads by itself: scripts, styles, images

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        a = dict(attrs)
        for key in ("id", "name"):
            if a.get(key) and (key == "id" or tag == "a"):
                self.ids.add(a[key] or "")
        for key in ("href", "src"):
            if a.get(key) and tag in ("a", "img", "link", "script", "source", "iframe"):
                self.links.append(a[key] or "")
                if tag != "a" and not (tag == "link" and "stylesheet" not in (a.get("rel") or "")):
                    self.assets.append(a[key] or "")


def _parse(path: Path) -> _Page:
    page = _Page()
    page.feed(path.read_text(encoding="utf-8"))
    return page


def test_every_nav_page_is_built(site: Path):
    import yaml

    class _Loader(yaml.SafeLoader):
        pass

    # mkdocs.yml may use !!python/name tags (pymdownx); they do not matter here
    _Loader.add_multi_constructor("tag:yaml.org,2002:python/", lambda *a: None)
    nav = yaml.load(CONFIG.read_text(encoding="utf-8"), Loader=_Loader)["nav"]

    def pages(item):
        if isinstance(item, str):
            yield item
        elif isinstance(item, list):
            for x in item:
                yield from pages(x)
        elif isinstance(item, dict):
            for x in item.values():
                yield from pages(x)

    names = list(pages(nav))
    assert len(names) >= 20
    for md in names:
        html = site / (md[: -len(".md")] + ".html")
        assert html.is_file(), f"{md} listed in the nav but {html.name} not built"
        assert len(_parse(html).ids) > 3, f"{html} looks empty"


def test_internal_links_and_anchors_resolve(site: Path):
    pages = {p: _parse(p) for p in site.rglob("*.html")}
    assert len(pages) >= 20
    broken: list[str] = []
    for path, page in pages.items():
        for link in page.links:
            parts = urlsplit(link)
            if parts.scheme or parts.netloc or link.startswith(("mailto:", "data:", "javascript:")):
                continue  # external; the site must not depend on them (checked below)
            if not parts.path:
                target = path
            elif parts.path.startswith("/"):  # 404.html: absolute, the site served at its root
                target = site / unquote(parts.path).lstrip("/")
            else:
                target = (path.parent / unquote(parts.path)).resolve()
            if target.is_dir():
                target = target / "index.html"
            where = f"{path.relative_to(site)} -> {link}"
            if not target.exists():
                broken.append(f"{where}: no such file")
                continue
            if site.resolve() not in [target.resolve(), *target.resolve().parents]:
                broken.append(f"{where}: outside the site")
                continue
            frag = unquote(parts.fragment)
            if frag and target.suffix == ".html":
                ids = pages[target].ids if target in pages else _parse(target).ids
                if frag not in ids:
                    broken.append(f"{where}: no id {frag!r} there")
    assert not broken, f"{len(broken)} broken links:\n" + "\n".join(broken[:50])


def test_no_external_assets(site: Path):
    """The site works offline: its scripts, styles and images are all local."""
    remote = [
        f"{path.relative_to(site)}: {asset}"
        for path in site.rglob("*.html")
        for asset in _parse(path).assets
        if urlsplit(asset).scheme or asset.startswith("//")
    ]
    assert not remote, "\n".join(remote[:20])


def _chromium() -> str:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        exe = shutil.which(name)
        if exe:
            return exe
    if IN_CI:
        pytest.fail("chromium not found in CI: .ci/run installs it (apt-get install chromium)")
    pytest.skip("chromium not installed (apt-get install chromium)")


def _dump_dom(chromium: str, url: str, profile: str) -> subprocess.Popen:
    cmd = [
        chromium,
        "--headless",
        "--no-sandbox",  # CI runs as root
        "--disable-gpu",
        "--disable-dev-shm-usage",
        "--no-first-run",
        f"--user-data-dir={profile}",
        "--virtual-time-budget=5000",  # let the theme's scripts run
        "--dump-dom",
        url,
    ]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)


class _Rendered(HTMLParser):
    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.text: list[str] = []
        self.stack: list[str] = []
        self.nav_links = 0
        self.in_nav = 0
        self.h1 = ""

    def handle_starttag(self, tag, attrs):
        classes = (dict(attrs).get("class") or "").split()
        if tag == "nav" and "md-nav" in classes:
            self.in_nav += 1
        if tag == "a" and self.in_nav:
            self.nav_links += 1
        self.stack.append(tag)

    def handle_endtag(self, tag):
        if tag == "nav" and self.in_nav:
            self.in_nav -= 1
        if self.stack and self.stack[-1] == tag:
            self.stack.pop()

    def handle_data(self, data):
        if "script" in self.stack[-1:] or "style" in self.stack[-1:]:
            return
        if "h1" in self.stack and not self.h1:
            self.h1 = data.strip()
        self.text.append(data)


def test_pages_render_in_headless_chromium(site: Path):
    chromium = _chromium()
    with tempfile.TemporaryDirectory() as profiles:
        procs = {
            page: _dump_dom(chromium, (site / page).as_uri(), f"{profiles}/{k}")
            for k, page in enumerate(RENDERED)
        }
        dumps = {}
        for page, proc in procs.items():
            out, _ = proc.communicate(timeout=120)
            assert proc.returncode == 0, f"chromium failed on {page}"
            dumps[page] = out
    for page, expected in RENDERED.items():
        dom = _Rendered()
        dom.feed(dumps[page])
        text = " ".join(" ".join(dom.text).split())
        assert len(text) > 500, f"{page}: the rendered body is (nearly) empty"
        assert dom.nav_links >= 20, f"{page}: no navigation rendered ({dom.nav_links} links)"
        assert dom.h1, f"{page}: no title"
        assert expected in text, f"{page}: {expected!r} not shown"


def test_yaml_reference_covers_every_key():
    """The generated YAML reference has a row, a type and a description for every key."""
    from safefilter.experiment import config as C
    from safefilter.experiment.yaml_reference import missing_descriptions, models, render_markdown

    assert missing_descriptions() == [], "add a description to yaml_reference.DESCRIPTIONS"
    found = set(models())
    assert C.ExperimentConfig in found and set(C.TRIGGER_SPECS.values()) <= found
    text = render_markdown()
    sections = text.split("\n#")
    for model in found:
        (section,) = [s for s in sections if f"{{#{model.__name__.lower()}}}" in s]
        for name, field in model.model_fields.items():
            key = field.alias or name
            assert f"| `{key}` |" in section, f"{model.__name__}.{name} missing"
