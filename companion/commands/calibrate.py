"""``companion calibrate``: camera intrinsics from ChArUco board images -> OpenCV calibration YAML."""

from __future__ import annotations

import argparse
import re
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from companion.errors import VisionError

_BOARD_RE = re.compile(r"^\s*(\d+)\s*[xX]\s*(\d+)\s*$")


def _board_size(text: str) -> tuple[int, int]:
    m = _BOARD_RE.match(text)
    if not m:
        raise argparse.ArgumentTypeError(f"expected SQUARES_XxSQUARES_Y like 7x5, got {text!r}")
    return int(m.group(1)), int(m.group(2))


def _positive_m(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a length in m, got {text!r}") from None
    if not value > 0.0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


def register(sub: Any, common: argparse.ArgumentParser) -> None:
    """Add the ``calibrate`` subcommand."""
    p = sub.add_parser(
        "calibrate",
        parents=[common],
        help="calibrate the camera from ChArUco board images",
        description="Fit camera intrinsics to images of a ChArUco board; write OpenCV's calibration YAML "
        "(camera.calibration_file reads it).",
    )
    p.add_argument("--images", metavar="DIR_OR_GLOB", help="directory of images, or a glob like 'cal/*.png'")
    p.add_argument(
        "--board", type=_board_size, default=(7, 5), metavar="XxY", help="squares across x down (default 7x5)"
    )
    p.add_argument("--square-m", type=_positive_m, default=0.04, metavar="M", help="square side, m (0.04)")
    p.add_argument("--marker-m", type=_positive_m, default=0.03, metavar="M", help="marker side, m (0.03)")
    p.add_argument(
        "--dictionary", default="DICT_5X5_100", help="ArUco dictionary of the board (DICT_5X5_100)"
    )
    p.add_argument(
        "--legacy", action="store_true", help="board made by OpenCV < 4.6 or calib.io (even rows only)"
    )
    p.add_argument("--min-corners", type=int, default=6, metavar="N", help="corners a view needs (6)")
    p.add_argument("--out", type=Path, metavar="FILE.yaml", help="where to write the calibration")
    p.add_argument(
        "--board-image",
        type=Path,
        metavar="FILE.png",
        help="also write a printable image of the board (100 px per square) and stop if no --images",
    )
    p.set_defaults(run=run)


def _read_images(paths: list[Path]) -> Iterator[tuple[str, npt.NDArray[np.uint8]]]:
    import cv2

    for path in paths:
        image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if image is None:
            print(f"companion: skipping {path}: not a readable image", file=sys.stderr)
            continue
        yield str(path), np.asarray(image, dtype=np.uint8)


def run(args: argparse.Namespace) -> int:
    """Calibrate from the images and write the YAML; VisionError goes to the CLI (exit 1)."""
    import cv2

    from companion.vision.calibration import CharucoBoardSpec, calibrate_charuco, write_calibration
    from companion.vision.camera import image_paths
    from companion.vision.markers import aruco_dictionary

    aruco_dictionary(args.dictionary)  # a clear error for a misspelt name before any image is read
    spec = CharucoBoardSpec(
        args.board[0], args.board[1], args.square_m, args.marker_m, args.dictionary, args.legacy
    )
    if args.board_image is not None:
        px = 100
        image = spec.board().generateImage((spec.squares_x * px, spec.squares_y * px), marginSize=px // 2)
        if not cv2.imwrite(str(args.board_image), image):
            raise VisionError(f"--board-image: cannot write {args.board_image}")
        print(f"board image: {args.board_image}")
        if args.images is None:
            return 0
    if args.images is None or args.out is None:
        raise VisionError("calibrate needs --images DIR_OR_GLOB and --out FILE.yaml")
    paths = image_paths(args.images)
    if not paths:
        raise VisionError(f"--images: no image files in {args.images!r}")
    result = calibrate_charuco(_read_images(paths), spec, min_corners=args.min_corners)
    write_calibration(args.out, result.calibration)
    K = result.calibration.camera_matrix
    dist = ", ".join(f"{d:.5f}" for d in result.calibration.distortion)
    print(
        f"calibrated from {result.views_used} of {result.views_used + len(result.views_rejected)} images "
        f"({result.corners_used} corners): fx {K[0, 0]:.2f} fy {K[1, 1]:.2f} cx {K[0, 2]:.2f} "
        f"cy {K[1, 2]:.2f} px, distortion [{dist}]"
    )
    print(f"reprojection RMS {result.rms_px:.3f} px -> {args.out}")
    for name in result.views_rejected:
        print(f"  no usable board in {name}", file=sys.stderr)
    if result.rms_px > 1.0:
        print("companion: warning: RMS above 1 px; check the board size and the images", file=sys.stderr)
    return 0
