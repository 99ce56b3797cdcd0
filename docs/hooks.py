"""MkDocs hook (mkdocs.yml `hooks:`): repository files on the site under their repository paths.

The pages link the repository's own files the way GitHub shows them, relative to the page:
`../models/default/closed-loop.png` from docs/. Those lie outside MkDocs' docs_dir, so MkDocs
would neither copy them nor check the links. Each linked file that exists is added to the site
under its repository path (models/default/closed-loop.png) and the link is rewritten to it, so it
renders and `mkdocs build --strict` validates it, anchors into Markdown pages included. A link to
a path that is not a file of the repository is left as written: the strict build reports it.
"""

from __future__ import annotations

import os
import posixpath
import re
from pathlib import Path
from urllib.parse import unquote, urlsplit

from mkdocs.config.defaults import MkDocsConfig
from mkdocs.structure.files import File, Files, InclusionLevel
from mkdocs.structure.pages import Page

# A link target after `](` or `[ref]: `; code (fenced or inline) comes first in the alternation,
# so a `](...)` inside it is matched as code and kept as it is.
LINK = re.compile(
    r"(^[ \t]*```.*?^[ \t]*```|`[^`\n]*`)|(\]\(<?|^[ \t]*\[[^\]\n]+\]:[ \t]*<?)([^)\s>]+)",
    re.M | re.S,
)


def _links(markdown: str, page_path: str):
    """(absolute path, "?query#anchor" rest, match) of each relative link of a page."""
    for match in LINK.finditer(markdown):
        link = match.group(3)
        parts = urlsplit(link or "")
        if match.group(1) or parts.scheme or parts.netloc or not parts.path or link.startswith("/"):
            continue
        path = os.path.normpath(os.path.join(os.path.dirname(page_path), unquote(parts.path)))
        yield path, link[len(parts.path) :], match


def _site_uri(path: str, config: MkDocsConfig) -> str | None:
    """Where a path of the checkout lives on the site: docs/ at the top, the rest of the repository
    under its own path; None outside the repository."""
    root = os.path.dirname(os.path.abspath(config.config_file_path))
    for base in (config.docs_dir, root):
        if path.startswith(base + os.sep):
            return Path(os.path.relpath(path, base)).as_posix()
    return None


def on_files(files: Files, config: MkDocsConfig) -> Files:
    root = os.path.dirname(os.path.abspath(config.config_file_path))
    pending = list(files.documentation_pages())
    while pending:
        page = pending.pop()
        for path, _, _ in _links(page.content_string, page.abs_src_path):
            uri = _site_uri(path, config)
            if not uri or not os.path.isfile(path) or files.get_file_from_path(uri) is not None:
                continue  # outside the repository, not a file, or on the site already (docs/)
            # Not in the nav, so `omitted_files: warn` does not fail the build on them.
            file = File(
                uri, root, config.site_dir, config.use_directory_urls, inclusion=InclusionLevel.NOT_IN_NAV
            )
            if any(f.dest_uri == file.dest_uri for f in files):
                # The repository's README.md would be the site's index.html, which docs/index.md is.
                file.dest_uri = posixpath.join(posixpath.splitext(uri)[0], "index.html")
            files.append(file)
            if file.is_documentation_page():
                pending.append(file)  # its own links too: the model card's pictures
    return files


def on_page_markdown(markdown: str, page: Page, config: MkDocsConfig, files: Files) -> str:
    here = posixpath.dirname(page.file.src_uri)
    out, end = [], 0
    for path, rest, match in _links(markdown, page.file.abs_src_path):
        uri = _site_uri(path, config)
        file = files.get_file_from_path(uri) if uri else None
        # Only a link to a file on the site is rewritten (relative to where this page is on it).
        if file is not None and os.path.normpath(file.abs_src_path) == path:
            out += [markdown[end : match.start(3)], posixpath.relpath(uri, here or ".") + rest]
            end = match.end(3)
    return "".join(out) + markdown[end:]
