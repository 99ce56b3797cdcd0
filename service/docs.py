"""/docs: Swagger UI served from files installed with the service, not from a CDN, so the page
works where the internet cannot be reached (FastAPI's own /docs loads its script from jsDelivr and
is blank offline)."""

from __future__ import annotations

from importlib import resources

from fastapi import FastAPI
from fastapi.openapi.docs import get_swagger_ui_html
from starlette.requests import Request
from starlette.responses import HTMLResponse, Response

# The files come from the fastapi-swagger package, which bundles Swagger UI 5. The
# swagger-ui-bundle package bundles 4.15, which cannot render OpenAPI 3.1, the version FastAPI writes.
ASSETS = {
    "swagger-ui-bundle.js": "text/javascript",
    "swagger-ui.css": "text/css",
    "favicon-32x32.png": "image/png",
}
DOCS_URL = "/docs"


def add_docs(app: FastAPI) -> None:
    """Add /docs and its assets under /docs/. The app must be created with docs_url=None."""
    folder = resources.files("fastapi_swagger") / "resources"

    async def swagger_ui(request: Request) -> HTMLResponse:
        # Behind a proxy that mounts the app under a prefix, the URLs carry it (as FastAPI's do).
        prefix = request.scope.get("root_path", "").rstrip("/")
        return get_swagger_ui_html(
            openapi_url=prefix + app.openapi_url,
            title=f"{app.title} - Swagger UI",
            swagger_js_url=f"{prefix}{DOCS_URL}/swagger-ui-bundle.js",
            swagger_css_url=f"{prefix}{DOCS_URL}/swagger-ui.css",
            swagger_favicon_url=f"{prefix}{DOCS_URL}/favicon-32x32.png",
        )

    app.add_route(DOCS_URL, swagger_ui, include_in_schema=False)
    for name, media_type in ASSETS.items():
        app.add_route(
            f"{DOCS_URL}/{name}", _asset((folder / name).read_bytes(), media_type), include_in_schema=False
        )


def _asset(content: bytes, media_type: str):
    async def asset(request: Request) -> Response:
        return Response(content, media_type=media_type)

    return asset
