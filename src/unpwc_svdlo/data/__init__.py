"""Data: scan readers, pose files, sequences (KITTI odometry, folders, Ford Campus,
Apollo-SouthBay; ROS bags, MCAP files and Ouster pcaps) and the lidar simulator.

``read_scan(path)`` gives an (N, 4) float32 scan; ``open_sequence(root, seq)`` or
``dataset(name, ...)`` gives a :class:`Sequence`. See ``docs/datasets.md``.
"""

from unpwc_svdlo.data.apollo import ApolloSouthBaySequence
from unpwc_svdlo.data.base import Sequence
from unpwc_svdlo.data.folder import FolderSequence
from unpwc_svdlo.data.ford import FordCampusSequence
from unpwc_svdlo.data.kitti import KittiSequence, read_calib
from unpwc_svdlo.data.mcap_file import McapSequence
from unpwc_svdlo.data.ouster_pcap import OusterPcapSequence
from unpwc_svdlo.data.poses import (cam_to_lidar, lidar_to_cam, read_kitti_poses, read_tum_poses,
                                    write_kitti_cam0_poses, write_kitti_poses, write_tum_poses)
from unpwc_svdlo.data.preprocess import PreprocessConfig, prepare_for_loss, preprocess
from unpwc_svdlo.data.registry import DATASETS, dataset, open_sequence
from unpwc_svdlo.data.rosbag import RosbagSequence
from unpwc_svdlo.data.scans import SCAN_SUFFIXES, read_scan, write_scan
from unpwc_svdlo.data.simulate import SimConfig, simulate, simulate_sequence

__all__ = [
    "ApolloSouthBaySequence", "DATASETS", "FolderSequence", "FordCampusSequence",
    "KittiSequence", "McapSequence", "OusterPcapSequence", "PreprocessConfig",
    "RosbagSequence", "SCAN_SUFFIXES", "Sequence", "SimConfig", "cam_to_lidar", "dataset",
    "lidar_to_cam", "open_sequence", "prepare_for_loss", "preprocess", "read_calib",
    "read_kitti_poses", "read_scan", "read_tum_poses", "simulate", "simulate_sequence",
    "write_kitti_cam0_poses", "write_kitti_poses", "write_scan", "write_tum_poses",
]
