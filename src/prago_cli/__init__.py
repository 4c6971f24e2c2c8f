"""prago: Structure-from-Motion initialisation from objectness boxes (PRAGO, Taiana et al., 3DV 2024).

``prago_cli.run(images, boxes, config)`` is the Python API (:mod:`prago_cli.api`). Importing the package
stays cheap (no torch, no cv2): the API is imported on first use.
"""

__version__ = "0.1.0"


def run(images, boxes, config=None, **kwargs):
    """Reconstruct a folder of images with its boxes; see :func:`prago_cli.api.run`."""
    from prago_cli.api import run as _run

    return _run(images, boxes, config, **kwargs)
