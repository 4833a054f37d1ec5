"""Global BA (issue #8): on a map trained at the exact poses of a few synthetic keyframes,
Mapper.global_ba pulls perturbed keyframe poses back towards the ground truth and keeps
keyframe 0 (the world anchor) fixed."""
import dataclasses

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


def test_fused_global_ba_trains_every_submap_the_rays_see(one_thread):
    """With ``fused``, keyframes of submap 0 also train submap 1 where its box overlaps (the tie
    between the submaps' frames); without it, a submap with no sampled keyframe is untouched."""
    import copy

    from plgslam.submaps import FusedField
    field, mapper, kfs, gt, max_depth, matches = trained_setup(train_rounds=4)
    kfs.poses = apply_delta(gt, perturbations(N_KF, 1))
    other = copy.deepcopy(field)                      # submap 1: the same box, no keyframe of its own
    centres = [(field.lo + field.hi).double() / 2, field.hi.double()]
    for fused in (None, FusedField([field, other], centres)):
        before = other.features.detach().clone()
        mapper.ba = dataclasses.replace(mapper.ba, iters=5)
        mapper.global_ba({0: field, 1: other}, max_depth, matches, fused=fused)
        moved = float((other.features.detach() - before).abs().max())
        assert (moved > 0) == (fused is not None), moved
        assert torch.isfinite(kfs.poses).all()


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


def test_covisible_pairs_join_distant_keyframes_that_see_the_same_wall():
    """Keyframes 4 and 5 look at a wall 5 m away from the others' (the field of view is 4 m wide
    there): they can pair only with each other, and they are too close in the run; every other
    pair is at least the gap apart and sees the same wall."""
    xs = [0.0, 0.1, 0.2, 0.3, 5.0, 5.1, 0.05, 0.15]
    kfs, mapper = _line_of_keyframes(xs, [0] * 8, ["global_ba.covisible_gap=3", "global_ba.keyframes=8"])
    seen = set()
    for _ in range(20):
        pairs = mapper.covisible_pairs()
        members = [k for p in pairs for k in p]
        assert len(members) == len(set(members)) and len(pairs) <= 4, pairs
        assert all(abs(a - b) >= 3 for a, b in pairs), pairs
        assert not {4, 5} & set(members), pairs
        seen |= set(pairs)
    assert len(seen) >= 3, seen                     # drawn at random, not always the same pairs


def test_covisible_pairs_stay_within_the_submap_limit():
    kfs, mapper = _line_of_keyframes([0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7], [0, 1, 2, 0, 1, 2, 0, 1],
                                     ["global_ba.covisible_gap=2", "global_ba.keyframes=8"])
    for _ in range(20):
        pairs = mapper.covisible_pairs(max_submaps=2)
        assert pairs and len({kfs.frames[k].submap for p in pairs for k in p}) <= 2, pairs
        ids = mapper.global_keyframes(2, chosen=[k for p in pairs for k in p])
        assert ids[:2 * len(pairs)] == [k for p in pairs for k in p]        # the pairs come first
        assert len({kfs.frames[k].submap for k in ids}) <= 2, ids


def test_partners_swap_the_pairs_and_keep_the_rest_in_sequence():
    from plgslam.mapper import _partners
    assert _partners(5, [], "cpu").tolist() == [1, 2, 3, 4, 3]
    assert _partners(5, [(0, 3)], "cpu").tolist() == [3, 2, 3, 0, 3]


def test_global_ba_with_covisible_pairs_lowers_perturbed_keyframe_pose_error(one_thread):
    """The far pairs (0, 3), (0, 4) and (1, 4) warp and are matched into each other."""
    field, mapper, kfs, gt, max_depth, matches = trained_setup()
    mapper.ba = dataclasses.replace(mapper.ba, covisible=True, covisible_gap=3)
    pairs = mapper.covisible_pairs()
    assert pairs and all(abs(a - b) >= 3 for a, b in pairs), pairs
    feats = [sift_features(*(x.numpy() for x in (kfs.frames[k].rgb, kfs.image(k)[1])), 500) for k in range(N_KF)]
    matches.update({p: match_pair(feats[p[0]], feats[p[1]], kfs.K.double().numpy()) for p in pairs})
    assert any(matches[p] is not None for p in pairs)
    kfs.poses = apply_delta(gt, perturbations(N_KF, 1))
    before = pose_errors(kfs.poses, gt)
    ids = mapper.global_keyframes(chosen=[k for p in pairs for k in p])
    mapper.global_ba({0: field}, max_depth, matches, ids=ids, pairs=pairs)
    (t0, r0), (t1, r1) = before, pose_errors(kfs.poses, gt)
    # measured (seed 0, perturbation seeds 1 / 2 / 3): 2.62 / 2.59 / 2.38 -> 1.05 / 1.00 / 0.69 cm, against
    # 1.44 / 1.23 / 0.99 cm with the same keyframes and no pairs; rotation 1.43-1.47 -> 0.20-0.26 deg
    assert t1 < 0.7 * t0, (t0, t1)
    assert r1 < 0.5 * r0, (r0, r1)
