"""Input and output: images, boxes, intrinsics, COLMAP models and databases, PoserNet graph JSON.

Every convention shift (pixel origin, quaternion order, w2c/c2w, OpenCV/OpenGL axes) lives in
:mod:`prago_cli.io.conventions`.
"""
