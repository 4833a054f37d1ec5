"""Global BA (issue #8): on a map trained at the exact poses of a few synthetic keyframes,
Mapper.global_ba pulls perturbed keyframe poses back towards the ground truth and keeps
keyframe 0 (the world anchor) fixed."""

import numpy as np
import torch

from plgslam.config import load_config
from plgslam.datasets import SyntheticScene
from plgslam.features import match_pair, sift_features
from plgslam.field import TriplaneField
from plgslam.geometry import apply_delta
from plgslam.keyframes import KeyframeDatabase, backproject
from plgslam.mapper import Mapper

W, H, N_KF, GAP = 80, 60, 5, 4          #: 5 keyframes 4 frames (10 cm) apart
CFG = ["device=cpu", "backend=torch", "field.channels=8", "field.geo_voxels=[0.24,0.12]",
       "field.app_voxels=[0.24,0.12]", "render.n_stratified=16", "mapping.pixels=500",
       "global_ba.pixels=500", f"global_ba.keyframes={N_KF}", "global_ba.iters=150"]


def perturbations(n: int, seed: int) -> torch.Tensor:
    """(n, 6) pose updates: keyframe 0 none, the others 1-2 deg about a random axis and
    2-3 cm along a random direction."""
    rng = np.random.default_rng(seed)
    delta = torch.zeros(n, 6)
    for j in range(1, n):
        axis, move = rng.normal(size=3), rng.normal(size=3)
        delta[j, :3] = torch.tensor(axis / np.linalg.norm(axis) * np.radians(rng.uniform(1, 2)))
        delta[j, 3:] = torch.tensor(move / np.linalg.norm(move) * rng.uniform(0.02, 0.03))
    return delta


def pose_errors(P: torch.Tensor, gt: torch.Tensor) -> tuple[float, float]:
    """Mean translation (cm) and rotation (deg) error of poses (N, 4, 4) against gt, keyframe 0 left out."""
    t = (P[1:, :3, 3] - gt[1:, :3, 3]).norm(dim=-1) * 100
    R = gt[1:, :3, :3].transpose(-1, -2) @ P[1:, :3, :3]
    cos = ((R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)
    return float(t.mean()), float(torch.rad2deg(torch.arccos(cos)).mean())


def trained_setup(seed: int = 0, train_rounds: int = 10):
    """Keyframes at GT poses, a field trained on them with the poses fixed (20 iterations per
    round, each round centred on the next keyframe), the mapper and SIFT matches of neighbours."""
    cfg = load_config(None, CFG + [f"seed={seed}"])
    ds = SyntheticScene(width=W, height=H, n_frames=N_KF * GAP)
    frames = [ds[i * GAP] for i in range(N_KF)]
    K = torch.tensor(ds.intrinsics.K, dtype=torch.float32)
    gt = torch.tensor(np.stack([f.pose for f in frames]), dtype=torch.float32)
    kfs, gen = KeyframeDatabase(K, H, W, "cpu"), torch.Generator().manual_seed(seed)
    pts = []
    for f, T in zip(frames, gt):
        depth = torch.from_numpy(f.depth)
        kfs.add(f.index, torch.from_numpy(f.rgb), depth, T)
        pts.append(backproject(depth, K, T, 5000, gen))
    pts = torch.cat(pts)
    field = TriplaneField(pts.min(0).values - 0.5, pts.max(0).values + 0.5, cfg.field, "torch", generator=gen)
    mapper = Mapper(cfg.mapping, cfg.loss, cfg.render, cfg.field.truncation, kfs, cfg.global_ba, seed=seed)
    max_depth = 1.1 * max(float(f.depth.max()) for f in frames)
    for r in range(train_rounds):
        j = r % N_KF
        rgb, depth = kfs.image(j)
        mapper.run(field, rgb, depth, gt[j], 20, [k for k in range(N_KF) if k != j], max_depth,
                   optimize_poses=False)
    feats = [sift_features(f.rgb, f.depth, cfg.global_ba.sift_features) for f in frames]
    Kn = K.double().numpy()
    matches = {(a, b): match_pair(feats[a], feats[b], Kn) for b in range(N_KF) for a in range(max(0, b - 2), b)}
    return field, mapper, kfs, gt, max_depth, matches


def run_global_ba(seed: int = 0, perturbation_seed: int = 1) -> dict:
    """Perturb keyframes 1.. of a trained setup, run one global BA; errors before and after."""
    field, mapper, kfs, gt, max_depth, matches = trained_setup(seed)
    kfs.poses = apply_delta(gt, perturbations(N_KF, perturbation_seed))
    before, anchor = pose_errors(kfs.poses, gt), kfs.poses[0].clone()
    refined = mapper.global_ba({0: field}, max_depth, matches)
    return {"before": before, "after": pose_errors(kfs.poses, gt), "refined": refined,
            "anchor_moved": float((kfs.poses[0] - anchor).abs().max()), "matches": matches}


def test_global_ba_lowers_perturbed_keyframe_pose_error(one_thread):
    r = run_global_ba()
    (t0, r0), (t1, r1) = r["before"], r["after"]
    assert r["refined"] == list(range(N_KF))                       # every keyframe took part
    assert sum(m is not None for m in r["matches"].values()) >= 4  # the SIFT term was active
    assert 2.0 < t0 < 3.0 and 1.0 < r0 < 2.0                       # the perturbation as specified
    assert r["anchor_moved"] == 0.0                                # keyframe 0 stays where it was
    # measured (seed, perturbation seed) (0, 1): 2.62 -> 1.29 cm, 1.43 -> 0.28 deg; over 5 pairs the
    # translation error fell to 0.29-0.50 of its start and the rotation error to 0.11-0.26
    assert t1 < 0.7 * t0, (t0, t1)
    assert r1 < 0.5 * r0, (r0, r1)


def _line_of_keyframes(xs, submaps, cfg_extra=()):
    """Keyframes of a 2 m-deep wall seen straight on from x = ``xs`` (m), in ``submaps``, and a mapper."""
    cfg = load_config(None, CFG + list(cfg_extra))
    h, w = 12, 16
    K = torch.tensor([[8.0, 0, 8], [0, 8.0, 6], [0, 0, 1]])
    kfs = KeyframeDatabase(K, h, w, "cpu")
    for i, (x, s) in enumerate(zip(xs, submaps)):
        T = torch.eye(4)
        T[0, 3] = x
        kfs.add(i, torch.zeros(h, w, 3, dtype=torch.uint8), torch.full((h, w), 2.0), T, submap=s)
    return kfs, Mapper(cfg.mapping, cfg.loss, cfg.render, cfg.field.truncation, kfs, cfg.global_ba)



def test_global_ba_without_pose_updates_trains_the_map_and_keeps_the_poses(one_thread):
    """global_ba.optimize_poses=false: the keyframe poses stay exactly as given, the map still learns."""
    from dataclasses import replace
    field, mapper, kfs, gt, max_depth, matches = trained_setup(train_rounds=1)
    mapper.ba = replace(mapper.ba, optimize_poses=False, iters=5)
    kfs.poses = apply_delta(gt, perturbations(N_KF, 1))
    poses, features = kfs.poses.clone(), field.features.detach().clone()
    assert mapper.global_ba({0: field}, max_depth, matches) == list(range(N_KF))
    assert torch.equal(kfs.poses, poses)
    assert not torch.equal(field.features, features)
