"""Evaluation: the KITTI odometry metric, ATE, plots, and the ICP baselines (pose files live in
:mod:`unpwc_svdlo.data.poses` and are re-exported here)."""

from unpwc_svdlo.eval.kitti_metric import frame_errors, kitti_metrics, kitti_metrics_multi
from unpwc_svdlo.eval.plots import plot_segment_errors, plot_trajectory
from unpwc_svdlo.data.poses import (cam_to_lidar, lidar_to_cam, read_kitti_poses, read_tum_poses,
                                    write_kitti_poses, write_tum_poses)

__all__ = ["cam_to_lidar", "frame_errors", "kitti_metrics", "kitti_metrics_multi", "lidar_to_cam",
           "plot_segment_errors", "plot_trajectory", "read_kitti_poses", "read_tum_poses", "write_kitti_poses", "write_tum_poses"]
