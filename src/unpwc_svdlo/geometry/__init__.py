"""SE(3) helpers."""

from unpwc_svdlo.geometry.kabsch import kabsch
from unpwc_svdlo.geometry.se3 import (accumulate, euler_to_matrix, pose_from_x,
                                      rotation_vector, to_matrix)

__all__ = ["accumulate", "euler_to_matrix", "kabsch", "pose_from_x", "rotation_vector",
           "to_matrix"]
