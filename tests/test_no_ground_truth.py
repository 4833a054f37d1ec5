"""Ground truth never enters the SLAM loop: the SIFT matches of the reprojection term and the
trajectory come from colour, depth, the intrinsics and the estimated poses alone.

SLAM runs once on the synthetic scene and once on a view of the same frames in which every
way to a ground-truth pose raises; both runs must agree exactly (CPU, one thread)."""
import numpy as np
import pytest
import torch

from plgslam.config import load_config
from plgslam.datasets import SyntheticScene
from plgslam.slam import SLAM

FRAMES = 9
#: the fast test configuration, at 80x60 (SIFT finds too few keypoints at 40x30), a keyframe every
#: 2 frames and global BA every 2 keyframes, so that matches feed both local and global BA
CFG = ["device=cpu", "backend=torch", "tracking.pixels=200", "tracking.iters=5", "mapping.pixels=400",
       "mapping.iters=5", "mapping.first_iters=30", "mapping.every=2", "mapping.keyframe_every=2",
       "global_ba.iters=3", "global_ba.every_keyframes=2", "field.channels=8",
       "field.geo_voxels=[0.24,0.12]", "field.app_voxels=[0.24,0.12]", "render.n_stratified=16", "mesh.voxel=0.1"]


class GroundTruthRead(AssertionError):
    pass


class BlindFrame:
    """A frame with colour, depth, index and timestamp; reading ``pose`` raises."""
    __slots__ = ("depth", "index", "rgb", "timestamp")

    def __init__(self, frame):
        self.index, self.timestamp, self.rgb, self.depth = frame.index, frame.timestamp, frame.rgb, frame.depth

    @property
    def pose(self):
        raise GroundTruthRead("the SLAM loop read a ground-truth pose")


class BlindDataset:
    """The frames and intrinsics of ``dataset`` and nothing else: no GT poses (``has_gt`` False,
    ``gt_poses`` raises), no other attribute of the underlying dataset."""
    has_gt = False

    def __init__(self, dataset):
        self._frames, self.intrinsics = dataset, dataset.intrinsics

    def __len__(self):
        return len(self._frames)

    def __getitem__(self, i):
        return BlindFrame(self._frames[i])

    def gt_poses(self):
        raise GroundTruthRead("the SLAM loop read the ground-truth trajectory")


def _run(dataset):
    slam = SLAM(load_config(None, CFG))
    return slam, slam.run(dataset)


def test_blind_dataset_hides_ground_truth():
    blind = BlindDataset(SyntheticScene(width=80, height=60, n_frames=2))
    with pytest.raises(GroundTruthRead):
        _ = blind[0].pose
    with pytest.raises(GroundTruthRead):
        blind.gt_poses()
    with pytest.raises(AttributeError):
        blind[0].extra = 1                                  # no slot to smuggle a pose in
    assert not hasattr(blind, "_poses")


@pytest.mark.slow
def test_sift_matches_and_trajectory_use_no_ground_truth(one_thread):
    scene = SyntheticScene(width=80, height=60, n_frames=FRAMES)
    slam_gt, res_gt = _run(scene)
    slam_blind, res_blind = _run(BlindDataset(scene))
    assert res_gt.gt_poses is not None and res_blind.gt_poses is None
    # not vacuous: matches were found, and local and global BA ran with them
    found = [k for k, m in slam_gt.keyframes.matches.items() if m is not None]
    assert len(slam_gt.keyframes) == 5 and len(found) >= 3, slam_gt.keyframes.matches
    assert slam_gt.timings["global_ba"] > 0
    assert slam_gt.keyframes.matches.keys() == slam_blind.keyframes.matches.keys()
    for key, m in slam_gt.keyframes.matches.items():
        other = slam_blind.keyframes.matches[key]
        assert (m is None) == (other is None), key
        if m is not None:
            torch.testing.assert_close(m[0], other[0], rtol=0, atol=0)
            torch.testing.assert_close(m[1], other[1], rtol=0, atol=0)
    for k, f in slam_gt.keyframes.sift.items():
        np.testing.assert_array_equal(f.uv, slam_blind.keyframes.sift[k].uv)
    np.testing.assert_array_equal(res_gt.poses, res_blind.poses)
    assert np.abs(res_gt.poses[-1, :3, 3]).sum() > 0.05      # the camera moved: the comparison bites
