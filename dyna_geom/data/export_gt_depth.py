"""Command line: export KITTI ground-truth depth for a split to an object-free ``.npz``.

Usage::

    python -m dyna_geom.data.export_gt_depth --data_path KITTI_RAW --split_file test_files.txt \\
        --output gt_depths.npz [--gt velodyne|improved] [--gt_root DEPTH_ANNOTATED_ROOT]

The file loads on current NumPy without ``allow_pickle``; read it with
:func:`dyna_geom.data.kitti.load_gt_depths`.
"""

from __future__ import annotations

import argparse
import logging

from dyna_geom.data.kitti import export_gt_depth

__all__ = ["main"]


def main(argv: list[str] | None = None) -> int:
    """Parse ``argv`` and export; returns the process exit code."""
    p = argparse.ArgumentParser(
        prog="python -m dyna_geom.data.export_gt_depth", description=__doc__
    )
    p.add_argument("--data_path", required=True, help="KITTI raw root (holding <date>/)")
    p.add_argument("--split_file", required=True, help="split file, 'folder frame side' per line")
    p.add_argument("--output", required=True, help="output .npz path")
    p.add_argument("--gt", choices=("velodyne", "improved"), default="velodyne")
    p.add_argument("--gt_root", default=None, help="root of the improved depth maps")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    n = export_gt_depth(
        args.data_path, args.split_file, args.output, gt=args.gt, gt_root=args.gt_root
    )
    print(f"wrote {n} depth maps to {args.output}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
