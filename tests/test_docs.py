"""The documentation: the MkDocs site builds with --strict (a broken link, a missing anchor or a
page left out of the navigation fails), every image it embeds is in the built site, the REST
contract (docs/api.md) names every route of the service's /openapi.json, the README stays short
and its links resolve, and every CLI command has its help."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from html.parser import HTMLParser
from pathlib import Path
from urllib.parse import unquote, urlsplit

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
MKDOCS = Path(sys.executable).with_name("mkdocs")


class _Images(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.sources: list[str] = []

    def handle_starttag(self, tag, attrs):
        if tag == "img":
            self.sources += [value for name, value in attrs if name == "src" and value]


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    if not MKDOCS.exists() and shutil.which("mkdocs") is None:
        pytest.fail("mkdocs is not installed: it is in the dev extra (pip install -e '.[dev]')")
    out = tmp_path_factory.mktemp("site")
    command = [str(MKDOCS) if MKDOCS.exists() else "mkdocs", "build", "--strict", "--site-dir", str(out)]
    result = subprocess.run(
        command,
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
        env={"NO_MKDOCS_2_WARNING": "1", "PATH": str(Path(sys.executable).parent) + ":/usr/bin:/bin"},
    )
    assert result.returncode == 0, f"mkdocs build --strict failed:\n{result.stdout}\n{result.stderr}"
    return out


def test_the_site_builds_strictly_with_every_page(site):
    for page in (
        "index",
        "getting-started",
        "labelling",
        "training",
        "service",
        "api",
        "deploy",
        "changelog",
        "benchmarks/index",
        "benchmarks/queries",
        "benchmarks/methods",
        "benchmarks/pace",
        "benchmarks/learning",
        "benchmarks/trainer",
        "benchmarks/render",
        "benchmarks/service",
        "benchmarks/stats",
    ):
        html = site / (page.removesuffix("index") + "index.html" if page.endswith("index") else f"{page}/index.html")
        assert html.exists(), f"docs/{page}.md did not become {html.relative_to(site)}"


def test_every_embedded_image_is_in_the_built_site(site):
    """The plots stay in benchmarks/results/ (docs/benchmarks/results links there): each one a
    page embeds must have been copied into the site."""
    seen = 0
    for html in site.rglob("*.html"):
        parser = _Images()
        parser.feed(html.read_text())
        for src in parser.sources:
            parts = urlsplit(src)
            if parts.scheme or parts.netloc or src.startswith("data:"):
                continue
            target = (html.parent / unquote(parts.path)).resolve()
            assert target.is_file(), f"{html.relative_to(site)} embeds {src}, which is not in the site"
            seen += 1
    assert seen >= 20, f"only {seen} images embedded: the benchmark plots are missing"


@pytest.fixture(scope="module")
def openapi(tmp_path_factory) -> dict:
    """The app's own /openapi.json, built as tests/server builds the app (create_app, Settings)."""
    from fastapi.testclient import TestClient

    from server.app import create_app
    from server.settings import Settings

    folder = tmp_path_factory.mktemp("openapi")
    settings = Settings(database_url=f"sqlite:///{folder / 'rlhf.sqlite3'}", media_dir=folder / "media")
    with TestClient(create_app(settings)) as client:
        response = client.get("/openapi.json")
    assert response.status_code == 200, response.text
    return response.json()


def test_api_md_names_every_route_of_openapi_json(openapi):
    """docs/api.md is the project's REST contract: a route the app serves and the page does not
    name (as `METHOD /path`) fails here."""
    doc = (DOCS / "api.md").read_text()
    paths = openapi["paths"]
    assert len(paths) >= 20
    missing_paths = [path for path in paths if path not in doc]
    assert not missing_paths, f"docs/api.md does not mention {missing_paths}"
    missing_routes = [
        f"{method.upper()} {path}"
        for path, ops in paths.items()
        for method in ops
        if f"`{method.upper()} {path}`" not in doc
    ]
    assert not missing_routes, f"docs/api.md's endpoint table lacks {missing_routes}"


def test_api_md_names_no_route_the_app_lacks(openapi):
    doc = (DOCS / "api.md").read_text()
    served = {f"{method.upper()} {path}" for path, ops in openapi["paths"].items() for method in ops}
    named = set(re.findall(r"^\| `((?:GET|POST|PUT|PATCH|DELETE) /[^`]*)` \|", doc, re.M))
    assert named, "docs/api.md has no endpoint table"
    assert not named - served, f"docs/api.md names routes the app does not serve: {sorted(named - served)}"


def test_the_readme_is_short_and_its_links_resolve():
    readme = (ROOT / "README.md").read_text()
    assert readme.count("\n") <= 300, "the README is at most 300 lines; the rest belongs in docs/"
    links = re.findall(r"\]\(([^)\s]+)\)", readme)
    assert links, "the README links into the docs"
    for link in links:
        parts = urlsplit(link)
        if parts.scheme or link.startswith("#"):
            continue
        target = ROOT / unquote(parts.path)
        assert target.exists(), f"README.md links to {link}, which does not exist"
        if parts.fragment and target.suffix == ".md":
            slugs = {_slug(h) for h in re.findall(r"^#+ (.+?)(?: \{#[^}]*\})?$", target.read_text(), re.M)}
            slugs |= set(re.findall(r"\{#([^}]+)\}", target.read_text()))
            assert parts.fragment in slugs, f"README.md links to {link}: no such heading"


def _slug(heading: str) -> str:
    """Python-Markdown's toc slug: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"[^\w\s-]", "", heading.replace("`", "")).strip().lower()
    return re.sub(r"[-\s]+", "-", text)


def test_no_page_points_at_the_missing_api_md_or_at_readme_sections():
    """The REST contract is docs/api.md; the README no longer holds the how-to sections."""
    for path in [*DOCS.rglob("*.md"), ROOT / "trainer" / "service.py"]:
        if "results" in path.parts:
            continue
        text = path.read_text()
        assert "(api.md in its design notes" not in text and "contract (api.md)" not in text, path
        assert not re.search(r"the README's \"", text), f"{path} points at a README section that moved"


def test_every_cli_command_has_its_help():
    import typer.main

    from server.cli import app  # registers the trainer's and the launcher's commands too

    group = typer.main.get_command(app)

    def walk(command, name):
        if hasattr(command, "commands"):
            assert (command.help or "").strip(), f"`{name}` has no help"
            for sub, child in command.commands.items():
                yield from walk(child, f"{name} {sub}")
        else:
            yield name, command

    commands = dict(walk(group, "rlhf"))
    assert {
        "rlhf serve",
        "rlhf train",
        "rlhf teacher",
        "rlhf demo",
        "rlhf token create",
        "rlhf media prune",
        "rlhf render-policy",
    } <= set(commands)
    for name, command in commands.items():
        assert (command.help or "").strip(), f"`{name}` has no docstring to be its help"
