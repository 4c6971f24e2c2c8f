"""prago: Structure-from-Motion initialisation from objectness boxes (PRAGO, Taiana et al., 3DV 2024).

This module holds only the version: importing the package must stay cheap (no torch, no cv2).
"""

__version__ = "0.1.0"
