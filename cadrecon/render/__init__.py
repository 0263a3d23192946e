"""Cameras, trajectories and renderers: the posed views of every benchmark sample.

The torch pose algebra (VGGT's pose encoding) lives in `cadrecon.render.pose_encoding` and is not
imported here, so that rendering needs no torch.
"""

from cadrecon.render.renderers import RENDERERS, RendererUnavailable, RenderResult, Shading, build_renderer
from cadrecon.render.trajectory import HandheldOrbit, Trajectory

__all__ = ["RENDERERS", "HandheldOrbit", "RenderResult", "RendererUnavailable", "Shading", "Trajectory",
           "build_renderer"]
