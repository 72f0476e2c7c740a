"""A stand-in network for the odometry tests: the exact ground-truth motion between the
frames it is given, optionally perturbed, in the network's output convention."""

import types

import numpy as np
import torch

from unpwc_svdlo.data.preprocess import PreprocessConfig, preprocess

PRE = PreprocessConfig(num_points=256)


class GroundTruthStandIn(torch.nn.Module):
    """Returns the ground-truth motion between the frames it is given (recognised by their
    preprocessed clouds, preprocessed with ``pre``), in UnPWCSVDLO's output convention:
    ``(R, T)`` maps points of the source frame into the target frame, in float32 as a network
    gives them. ``perturb`` (4, 4) multiplies each motion from the left; pairs in
    ``nan_pairs`` come back NaN. No eigenvalues, as the mlp and svd_po2po heads, so the
    odometry computes them from the geometry."""

    def __init__(self, scans, poses, perturb=None, nan_pairs=(), pre=PRE):
        super().__init__()
        self.clouds = [preprocess(s, pre)[0] for s in scans]
        self.poses, self.perturb, self.nan_pairs = poses, perturb, set(nan_pairs)
        self.pairs = []

    def frame_of(self, pts):
        return next(i for i, c in enumerate(self.clouds) if torch.equal(c, pts))

    def forward(self, src_pts, src_nrm, tgt_pts, tgt_nrm):
        ms = []
        for b in range(src_pts.shape[0]):
            i, j = self.frame_of(src_pts[b]), self.frame_of(tgt_pts[b])
            self.pairs.append((i, j))
            m = np.linalg.inv(self.poses[j]) @ self.poses[i]
            if self.perturb is not None:
                m = self.perturb @ m
            m = torch.from_numpy(m).float()
            if (i, j) in self.nan_pairs:
                m = m * float("nan")
            ms.append(m)
        m = torch.stack(ms)
        return types.SimpleNamespace(R=m[:, :3, :3], T=m[:, :3, 3], eigvals=None)
