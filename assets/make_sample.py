"""Regenerate the demo sample ``assets/sample/`` from the PCL Kinect captures in ``../shared/data``.

Source: ``PointCloudLibrary/data``, ``tutorials/pairwise/capture000{1..5}.pcd`` (BSD-3-Clause), copied
byte for byte into ``../shared/data/pcl_pairwise_kinect_captures_noGT/``.

For each capture the script:

1. checks the file against the ``SHA256SUMS`` of the source folder;
2. reads it with the project's PCD reader (``engine.io.read_scan_file``), which drops the NaN points
   (the invalid pixels of the organised 640x480 cloud) and turns ``VIEWPOINT`` into the scan's pose prior;
3. decimates it with a voxel grid: the points are binned into cubes of ``--voxel`` metres (default
   0.02), with the grid anchored at the origin of the capture's own frame, and every non-empty cube
   becomes one point, the centroid of its points (computed in float64). The output points are in
   lexicographic order of their cube index;
4. writes the result with ``engine.io.pcd.write_pcd`` as binary PCD v0.7 with float32 ``x y z``, keeping
   the original ``VIEWPOINT``, under the original file name.

It then writes ``SHA256SUMS`` for the output files and prints a table of point counts and sizes.
The result is the same on every run (no randomness).

Usage (from the repository root)::

    .venv/bin/python assets/make_sample.py [--src DIR] [--out DIR] [--voxel METRES]
"""

from __future__ import annotations

import argparse
import hashlib
import shutil
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DEFAULT_SRC = REPO.parent / "shared" / "data" / "pcl_pairwise_kinect_captures_noGT"
DEFAULT_OUT = REPO / "assets" / "sample"
FILES = [f"capture000{i}.pcd" for i in range(1, 6)]
LICENSE = "LICENSE.PCL-data.txt"


def say(text: str = "") -> None:
    sys.stdout.write(text + "\n")


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def check_sources(src: Path) -> None:
    sums = src / "SHA256SUMS"
    if not sums.is_file():
        raise SystemExit(f"{sums} not found: is ../shared/data there?")
    expected = {}
    for line in sums.read_text().splitlines():
        parts = line.split()
        if len(parts) == 2:
            expected[parts[1].lstrip("*")] = parts[0]
    for name in FILES:
        got = sha256(src / name)
        if expected.get(name) != got:
            raise SystemExit(f"{src / name}: SHA-256 {got} does not match SHA256SUMS ({expected.get(name)})")


def voxel_centroids(points: np.ndarray, voxel: float) -> np.ndarray:
    """One point per occupied ``voxel`` cube: the centroid of the points inside it (float64)."""
    keys = np.floor(points / voxel).astype(np.int64)
    _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    out = np.empty((counts.size, 3))
    for j in range(3):
        out[:, j] = np.bincount(inverse, weights=points[:, j], minlength=counts.size) / counts
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--src", type=Path, default=DEFAULT_SRC, help="folder with capture000{1..5}.pcd")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help="sample folder to write")
    ap.add_argument("--voxel", type=float, default=0.02, help="voxel edge in metres (default 0.02)")
    args = ap.parse_args(argv)

    from engine.io import read_scan_file
    from engine.io.pcd import write_pcd

    check_sources(args.src)
    args.out.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(args.src / LICENSE, args.out / LICENSE)
    say(f"source: {args.src}")
    say(f"voxel:  {args.voxel} m")
    say()
    say("| file | source points | finite points | sample points | bytes |")
    say("|---|---:|---:|---:|---:|")
    total = 0
    sums = []
    for name in FILES:
        scan = read_scan_file(args.src / name, name)[0]
        header_points = int(scan.metadata.get("header_point_count", scan.num_points))
        pts = voxel_centroids(scan.points, args.voxel)
        dest = write_pcd(
            args.out / name, pts, data="binary", dtype=np.float32, viewpoint=scan.world_from_scan_prior
        )
        dest.chmod(0o644)  # the atomic writer's temporary file is created 0600
        size = dest.stat().st_size
        total += size
        sums.append(f"{sha256(dest)}  {name}")
        say(f"| {name} | {header_points} | {scan.num_points} | {len(pts)} | {size} |")
    (args.out / "SHA256SUMS").write_text("\n".join(sums) + "\n")
    say()
    say(f"total: {total} bytes in {len(FILES)} files, written to {args.out}")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(REPO))
    raise SystemExit(main())
