"""Tracking on real sequences: plgslam against Open3D's classic RGB-D odometry, same frames.

Each sequence is read once through plgslam's loader (same association, resize and depth), then
tracked by every system, one after the other in this process (each Open3D peer in a child
process under ``--peer-timeout``: its frame-to-model pipeline has been seen to hang):

    plgslam        plgslam.SLAM as ``plgslam run`` configures it (the sensor preset unless --config), per seed
    plgslam_odometry  plgslam's tracking front end alone (dense odometry against its keyframes, no map)
    o3d_f2f        Open3D RGB-D odometry (hybrid photometric + geometric term), frame to frame
    o3d_f2kf       the same against the last keyframe; a new keyframe after 0.1 m or 10 degrees
    o3d_f2m        Open3D's dense SLAM (t.pipelines.slam): frame to model, TSDF voxel blocks, raycast

Scores: ATE RMSE / mean / max (cm, after rigid alignment) and frames per second of the frame
loop (plgslam: tracking and mapping; its final global BA and meshing are not counted); for
plgslam also the tracking time per frame, mean and median (the first frame, which starts the
map, left out of the median).

    python -m benchmarks.real_data --device cpu --size 320x240 --seeds 0 1 2
    python -m benchmarks.real_data --device cuda --sequences teddy fr1_rpy --out benchmarks/results/real-data-h100.json

Data: the teddy clip (``../shared/data/tum_fr3_teddy``) and TUM fr1/rpy (``data/tum_fr1_rpy``; see
``benchmarks/data.md``); ``--data NAME=PATH`` names another folder, for one of these or for a
sequence of your own (then list NAME in ``--sequences``; ``--data demo=demo`` is the synthetic
scene, rendered without sensor noise). Open3D is a benchmark-only
dependency (``pip install open3d``); without it the peers are reported as not run.
"""
from __future__ import annotations

import argparse
import pathlib
import subprocess
import sys
import tempfile
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
SEQUENCES = {"teddy": [ROOT.parent / "shared/data/tum_fr3_teddy", ROOT / "shared/data/tum_fr3_teddy"],
             "fr1_rpy": [ROOT / "data/tum_fr1_rpy"]}
PEERS = ("plgslam_odometry", "o3d_f2f", "o3d_f2kf", "o3d_f2m")
KEYFRAME_MOVE = (0.1, np.deg2rad(10.0))     #: o3d_f2kf: metres / radians from the keyframe that start a new one


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sequences", nargs="+", default=list(SEQUENCES), metavar="NAME",
                   help=f"{' '.join(SEQUENCES)}, or a NAME given by --data")
    p.add_argument("--data", nargs="*", default=[], metavar="NAME=PATH", help="folder of a sequence")
    p.add_argument("--device", default="cuda", choices=["cpu", "cuda"])
    p.add_argument("--size", default="640x480", help="WxH the frames are resized to")
    p.add_argument("--frames", type=int, help="at most this many frames per sequence")
    p.add_argument("--seeds", nargs="*", type=int, default=[0], help="plgslam seeds (none: the peers alone)")
    p.add_argument("--config", help="plgslam config file or preset (default: the data's sensor preset)")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="plgslam config overrides")
    p.add_argument("--peers", nargs="*", default=list(PEERS), choices=PEERS)
    p.add_argument("--peer-timeout", type=float, default=900.0, help="seconds each Open3D peer may take")
    p.add_argument("--out", help="JSON file to write (default: benchmarks/results/real-data-<device>.json)")
    p.add_argument("--peer", choices=PEERS, help=argparse.SUPPRESS)          # child mode: one peer
    p.add_argument("--frames-file", help=argparse.SUPPRESS)
    return p


def size_of(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise SystemExit(f"--size must look like 640x480, got {text!r}") from None
    if w < 16 or h < 16:
        raise SystemExit(f"--size must be at least 16x16, got {text!r}")
    return w, h


def folder_of(name: str, given: dict) -> pathlib.Path | str | None:
    """The folder of sequence ``name`` (``demo``: the synthetic scene), None if not found."""
    if name in given:
        return given[name] if given[name] == "demo" else pathlib.Path(given[name])
    return next((p for p in SEQUENCES.get(name, ()) if p.is_dir()), None)


def open_sequence(folder, size: tuple[int, int], frames: int | None):
    """The dataset in ``folder`` resized to ``size`` (W, H); ``demo``: the synthetic scene rendered
    at that size (``frames`` of it, 100 by default)."""
    from plgslam.datasets import open_dataset
    if folder == "demo":
        return open_dataset("demo", width=size[0], height=size[1], n_frames=frames or 100)
    return open_dataset(folder, resize=size)


def ate_row(poses: np.ndarray, gt: np.ndarray, seconds: float) -> dict:
    from plgslam import eval as ev
    a = ev.ate(poses, gt)
    return {"ate_rmse_cm": a["rmse_cm"], "ate_mean_cm": a["mean_cm"], "ate_max_cm": a["max_cm"],
            "frames": int(len(poses)), "fps": len(poses) / seconds if seconds > 0 else None, "seconds": seconds}


def run_plgslam(frames: dict, dataset, args, seed: int) -> dict:
    """One plgslam run over the preloaded ``frames`` (see :func:`load_frames`) of ``dataset``,
    configured as ``plgslam run`` would (its sensor preset unless --config): the frame loop
    timed (every frame tracked and mapped), then its final global BA rounds (not timed, as in the
    paper's per-frame figure); no mesh."""
    from plgslam import SLAM
    from plgslam.runner import choose_config
    cfg, _ = choose_config(dataset, args.config, [f"device={args.device}", f"seed={seed}", *args.set])
    slam = SLAM(cfg, intrinsics=dataset.intrinsics)
    n = len(frames["rgb"])
    t0, per_frame = time.perf_counter(), []
    for i in range(n):
        before = slam.timings["track"]
        slam.track(frames["rgb"][i], frames["depth"][i], float(frames["t"][i]))
        per_frame.append(slam.timings["track"] - before)
    slam.flush()
    loop = time.perf_counter() - t0
    slam.finish()
    row = ate_row(slam.trajectory(), frames["gt"], loop)
    row.update(seed=seed, tracking_failures=len(slam.failures), track_s_per_frame=slam.timings["track"] / n,
               track_ms_median=float(np.median(per_frame[1:])) * 1e3 if n > 1 else None,
               finish_s=time.perf_counter() - t0 - loop, ba_graph_captures=slam.mapper.captures,
               ba_graph_error=slam.mapper.graph_error)
    slam.close()
    return row


# ---- Open3D peers (child process) -------------------------------------------------------------

def _o3d_frames(path: str):
    z = np.load(path)
    return z["rgb"], z["depth"], z["K"]


def _legacy_rgbd(o3d, rgb, depth):
    return o3d.geometry.RGBDImage.create_from_color_and_depth(
        o3d.geometry.Image(np.ascontiguousarray(rgb)), o3d.geometry.Image(np.ascontiguousarray(depth)),
        depth_scale=1.0, depth_trunc=4.0, convert_rgb_to_intensity=True)


def _moved(T: np.ndarray) -> tuple[float, float]:
    angle = np.arccos(np.clip((np.trace(T[:3, :3]) - 1) / 2, -1, 1))
    return float(np.linalg.norm(T[:3, 3])), float(angle)


def odometry_peer(o3d, rgb, depth, K, keyframes: bool) -> np.ndarray:
    """(N, 4, 4) T_wc by Open3D's hybrid RGB-D odometry against the previous frame or keyframe."""
    h, w = depth.shape[1:]
    intr = o3d.camera.PinholeCameraIntrinsic(w, h, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    option, term = o3d.pipelines.odometry.OdometryOption(), o3d.pipelines.odometry.RGBDOdometryJacobianFromHybridTerm()
    poses, ref, T_ref, rel = [np.eye(4)], _legacy_rgbd(o3d, rgb[0], depth[0]), np.eye(4), np.eye(4)
    for i in range(1, len(rgb)):
        cur = _legacy_rgbd(o3d, rgb[i], depth[i])
        ok, T, _ = o3d.pipelines.odometry.compute_rgbd_odometry(cur, ref, intr, rel, term, option)
        rel = T if ok else rel                   # current -> reference; a failure keeps the last motion
        poses.append(T_ref @ rel)
        t, r = _moved(rel)
        if not keyframes or not ok or t > KEYFRAME_MOVE[0] or r > KEYFRAME_MOVE[1]:
            ref, T_ref, rel = cur, poses[-1], np.eye(4)
    return np.stack(poses)


def model_peer(o3d, rgb, depth, K, device: str) -> np.ndarray:
    """(N, 4, 4) T_wc by Open3D's frame-to-model dense SLAM (5.9 mm voxels, 16^3 blocks, as its example)."""
    dev = o3d.core.Device("CUDA:0" if device == "cuda" and o3d.core.cuda.is_available() else "CPU:0")
    h, w = depth.shape[1:]
    Kt = o3d.core.Tensor(K, o3d.core.Dtype.Float64)
    T = np.eye(4)
    model = o3d.t.pipelines.slam.Model(3.0 / 512, 16, 40000, o3d.core.Tensor(T), dev)
    frame = o3d.t.pipelines.slam.Frame(h, w, Kt, dev)
    raycast = o3d.t.pipelines.slam.Frame(h, w, Kt, dev)
    poses = []
    for i in range(len(rgb)):
        frame.set_data_from_image("depth", o3d.t.geometry.Image(o3d.core.Tensor(depth[i])).to(dev))
        colour = np.ascontiguousarray(rgb[i], dtype=np.float32) / 255.0      # float depth goes with float colour
        frame.set_data_from_image("color", o3d.t.geometry.Image(o3d.core.Tensor(colour)).to(dev))
        if i > 0:
            res = model.track_frame_to_model(frame, raycast, 1.0, 3.0, 0.07)
            T = T @ res.transformation.cpu().numpy()
        poses.append(T.copy())
        model.update_frame_pose(i, o3d.core.Tensor(T))
        model.integrate(frame, 1.0, 3.0, 8.0)
        model.synthesize_model_frame(raycast, 1.0, 0.1, 3.0, 8.0, False)
    return np.stack(poses)


def odometry_front_end(rgb, depth, K, config, sets) -> np.ndarray:
    """(N, 4, 4) T_wc by plgslam's odometry alone (Tracker.track_odometry), constant-velocity
    predictions, configured as plgslam is in this benchmark."""
    import torch
    from plgslam.config import load_config
    from plgslam.tracker import Tracker, predict_pose
    cfg = load_config(config, sets)
    Kt = torch.tensor(K, dtype=torch.float32)
    tracker = Tracker(cfg.tracking, cfg.loss, cfg.render, cfg.field.truncation, Kt, backend=cfg.backend)
    poses = []
    for i in range(len(rgb)):
        T_pred = predict_pose(poses[-2:], cfg.tracking.const_velocity) if poses else torch.eye(4)
        poses.append(tracker.track_odometry(torch.from_numpy(rgb[i]).float() / 255, torch.from_numpy(depth[i]),
                                            T_pred).pose)
    return torch.stack(poses).double().numpy()


def peer_main(args) -> int:
    rgb, depth, K = _o3d_frames(args.frames_file)
    t0 = time.perf_counter()
    if args.peer == "plgslam_odometry":
        z = np.load(args.frames_file)
        poses = odometry_front_end(rgb, depth, K, str(z["config"]) or None, list(z["sets"]))
        np.savez(args.frames_file + f".{args.peer}.npz", poses=poses, seconds=time.perf_counter() - t0)
        return 0
    import open3d as o3d
    if args.peer == "o3d_f2m":
        poses = model_peer(o3d, rgb, depth, K, args.device)
    else:
        poses = odometry_peer(o3d, rgb, depth, K, keyframes=args.peer == "o3d_f2kf")
    np.savez(args.frames_file + f".{args.peer}.npz", poses=poses, seconds=time.perf_counter() - t0)
    return 0


def run_peer(peer: str, frames_file: str, gt: np.ndarray, args) -> dict:
    cmd = [sys.executable, "-m", "benchmarks.real_data", "--peer", peer, "--frames-file", frames_file,
           "--device", args.device]
    try:
        done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=args.peer_timeout)
    except subprocess.TimeoutExpired:
        return {"not_run": f"timed out after {args.peer_timeout:.0f} s"}
    if done.returncode != 0:
        last = (done.stderr.strip().splitlines() or ["no output"])[-1]
        return {"not_run": f"failed: {last}"}
    z = np.load(frames_file + f".{peer}.npz")
    return ate_row(z["poses"], gt, float(z["seconds"]))


def load_frames(dataset, frames: int | None) -> dict:
    """The first ``frames`` frames in memory: rgb (N, H, W, 3) uint8, depth (N, H, W) metres,
    t (N,), K (3, 3), gt (N, 4, 4)."""
    n = len(dataset) if frames is None else min(frames, len(dataset))
    read = [dataset[i] for i in range(n)]
    return {"rgb": np.stack([f.rgb for f in read]), "depth": np.stack([f.depth.astype(np.float32) for f in read]),
            "t": np.array([f.timestamp for f in read]), "K": np.asarray(dataset.intrinsics.K, dtype=np.float64),
            "gt": np.asarray(dataset.gt_poses())[:n]}


def summary(rows: list[dict]) -> dict:
    """Mean and sample standard deviation over seeds of each measure."""
    out = {}
    for key in ("ate_rmse_cm", "ate_mean_cm", "ate_max_cm", "fps", "track_s_per_frame", "track_ms_median"):
        v = np.array([r[key] for r in rows if r.get(key) is not None], dtype=float)
        if len(v):
            out[key] = {"mean": float(v.mean()), "std": float(v.std(ddof=1)) if len(v) > 1 else 0.0, "n": len(v)}
    return out


def table(results: dict) -> str:
    lines = ["| sequence | system | ATE RMSE [cm] | mean [cm] | max [cm] | FPS | tracking [s/frame] | median [ms] |",
             "|---|---|---|---|---|---|---|---|"]
    for seq, res in results.items():
        s = res["plgslam"]["summary"]
        cell = lambda k, d=2: (f"{s[k]['mean']:.{d}f} ± {s[k]['std']:.{d}f}" if k in s else "-")
        lines.append(f"| {seq} | plgslam ({s.get('ate_rmse_cm', {}).get('n', 0)} seeds) | {cell('ate_rmse_cm')} | "
                     f"{cell('ate_mean_cm')} | {cell('ate_max_cm')} | {cell('fps', 1)} | {cell('track_s_per_frame', 3)} | "
                     f"{cell('track_ms_median', 1)} |")
        for peer in PEERS:
            r = res.get(peer)
            if r is None:
                continue
            if "not_run" in r:
                lines.append(f"| {seq} | {peer} | not run: {r['not_run']} | | | | | |")
            else:
                lines.append(f"| {seq} | {peer} | {r['ate_rmse_cm']:.2f} | {r['ate_mean_cm']:.2f} | "
                             f"{r['ate_max_cm']:.2f} | {r['fps']:.1f} | {1 / r['fps']:.3f} | |")
    return "\n".join(lines)


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.peer:
        return peer_main(args)
    from benchmarks.slam_runs import write_json
    from plgslam.config import data_preset
    from plgslam.datasets import format_of
    given = dict(item.split("=", 1) for item in args.data)
    size, results = size_of(args.size), {}
    try:
        import open3d  # noqa: F401
        peers = args.peers
    except ImportError:
        peers = [p for p in args.peers if not p.startswith("o3d_")]
    for name in args.sequences:
        folder = folder_of(name, given)
        if folder is None:
            where = ", ".join(map(str, SEQUENCES[name])) if name in SEQUENCES else "name its folder with --data NAME=PATH"
            print(f"{name}: not found ({where}); see benchmarks/data.md", file=sys.stderr)
            continue
        dataset = open_sequence(folder, size, args.frames)
        frames = load_frames(dataset, args.frames)
        rows = [run_plgslam(frames, dataset, args, s) for s in args.seeds]
        results[name] = {"folder": str(folder), "plgslam": {"rows": rows, "summary": summary(rows)}}
        with tempfile.TemporaryDirectory() as tmp:
            frames_file = str(pathlib.Path(tmp) / "frames.npz")
            cfg_name = args.config or data_preset(format_of(dataset)) or ""
            np.savez(frames_file, rgb=frames["rgb"], depth=frames["depth"], K=frames["K"], config=cfg_name,
                     sets=np.array(["device=cpu", *args.set], dtype=str))
            for peer in args.peers:
                results[name][peer] = run_peer(peer, frames_file, frames["gt"], args) if peer in peers else \
                    {"not_run": "open3d is not installed"}
        print(table({name: results[name]}), flush=True)
    out = pathlib.Path(args.out or ROOT / f"benchmarks/results/real-data-{args.device}.json")
    write_json(out, {"size": args.size, "device": args.device, "config": args.config, "set": args.set,
                     "frames": args.frames, "results": results, "table": table(results)})
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
