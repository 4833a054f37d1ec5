"""Write the first N frames of a sequence, resized as plgslam loads them, as a generic folder
(rgb/, depth/ as uint16 PNG at 1/5000 m, intrinsics.txt, poses.txt of the ground truth):
the same pixels in a fraction of the bytes, for machines that take a limited transfer.

    python benchmarks/gpu/export_frames.py data/tum_fr1_rpy .gpu/fr1s --frames 200 --size 320x240

Then ``python -m benchmarks.real_data --data fr1_rpy=.gpu/fr1s --sequences fr1_rpy --size 320x240
--config real_depth`` runs on exactly the frames of ``--data fr1_rpy=data/tum_fr1_rpy --frames 200``
(a generic folder gets no sensor preset: name it with --config).
"""
import argparse
import pathlib

import cv2
import numpy as np

from plgslam.datasets import open_dataset


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("src")
    p.add_argument("dst", type=pathlib.Path)
    p.add_argument("--frames", type=int, required=True)
    p.add_argument("--size", default="320x240", help="WxH")
    a = p.parse_args(argv)
    w, h = (int(v) for v in a.size.split("x"))
    ds = open_dataset(a.src, resize=(w, h))
    n = min(a.frames, len(ds))
    for sub in ("rgb", "depth"):
        (a.dst / sub).mkdir(parents=True, exist_ok=True)
    gt, png = np.asarray(ds.gt_poses())[:n], [cv2.IMWRITE_PNG_COMPRESSION, 9]
    for i in range(n):
        f = ds[i]
        name = f"{f.timestamp:.6f}.png"
        cv2.imwrite(str(a.dst / "rgb" / name), cv2.cvtColor(f.rgb, cv2.COLOR_RGB2BGR), png)
        cv2.imwrite(str(a.dst / "depth" / name), np.round(np.nan_to_num(f.depth) * 5000).astype(np.uint16), png)
    (a.dst / "poses.txt").write_text("".join(" ".join(f"{x:.9f}" for x in T.reshape(-1)) + "\n" for T in gt))
    K = ds.intrinsics
    (a.dst / "intrinsics.txt").write_text(f"{K.fx} {K.fy} {K.cx} {K.cy} 5000\n")
    print(f"{n} frames of {ds} -> {a.dst}")


if __name__ == "__main__":
    main()
