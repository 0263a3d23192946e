"""``cadrecon reconstruct``: a user's own photos or video of a part -> program, STEP, STL.

Stages, one module each (imported on use, so this package costs nothing to import):

* :mod:`~cadrecon.reconstruct.inputs`: image files or a video -> candidate frames (RGB uint8);
* :mod:`~cadrecon.reconstruct.camera_files`: camera files (cadrecon's JSON, COLMAP text, NeRF
  ``transforms.json``) -> per-frame OpenCV cameras, then the model's scale convention;
* :mod:`~cadrecon.reconstruct.views`: background to white, the object centred and resized as
  the backbone was trained to see it, intrinsics and extrinsics kept consistent;
* :mod:`~cadrecon.reconstruct.checkpoint`: a Lightning checkpoint -> the model and its data settings;
* :mod:`~cadrecon.reconstruct.outputs`: the program as JSON for people, the solid (built in a
  crash-isolating worker) as STEP and STL, the preview image;
* :mod:`~cadrecon.reconstruct.pipeline`: :func:`~cadrecon.reconstruct.pipeline.reconstruct`,
  all of it in order, and ``main(argv)``, the command line.
"""

from cadrecon.reconstruct.errors import ReconstructError

__all__ = ["ReconstructError"]
