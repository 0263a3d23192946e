"""Renderers of a mesh from posed pinhole cameras, by name: ``egl`` (default) and ``raycast``."""

from __future__ import annotations

from typing import Any

from cadrecon.render.renderers.base import RENDERERS, Renderer, RendererUnavailable, RenderResult, Shading
from cadrecon.render.renderers.egl import EglRenderer
from cadrecon.render.renderers.raycast import RaycastRenderer


def build_renderer(name: str = "egl", **kwargs: Any) -> Renderer:
    """The renderer registered as ``name`` with constructor arguments ``kwargs``."""
    return RENDERERS.build(name, **kwargs)


__all__ = [
    "RENDERERS",
    "EglRenderer",
    "RaycastRenderer",
    "RenderResult",
    "Renderer",
    "RendererUnavailable",
    "Shading",
    "build_renderer",
]
