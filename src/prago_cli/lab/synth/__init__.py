"""Synthetic 7-Scenes-like view graphs for training and testing PRAGO's networks.

The generator simulates the *measurement process* of the paper's data rather than an error
distribution (``methods.md`` 7): indoor rooms with objects (:mod:`.scenes`), handheld Kinect-like
trajectories, objectness boxes with detector and proposal artefacts and oracle matching with wrong
associations (:mod:`.boxes`), keypoints on object surfaces and room structure inside matched boxes, and
OpenCV's 5-point solver with RANSAC (:mod:`.graphs`). Graphs are written in PoserNet's JSON format
(:mod:`prago_cli.lab.posernet_json`); :mod:`.stats` summarises a file; :mod:`.commands` holds the
``prago synth`` click group.

World frame: z up, metres; cameras use OpenCV axes (x right, y down, z forward).
"""
