"""SE(3) helpers."""

from unpwc_svdlo.geometry.kabsch import kabsch
from unpwc_svdlo.geometry.se3 import (accumulate, compose, euler_to_matrix, nearest_rigid,
                                      pose_from_x, rotation_vector, se3_log, to_matrix)

__all__ = ["accumulate", "compose", "euler_to_matrix", "kabsch", "nearest_rigid",
           "pose_from_x", "rotation_vector", "se3_log", "to_matrix"]
