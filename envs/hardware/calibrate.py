"""Calibrate the wrist camera at the observation pose against the robot base frame (ChArUco board).

    python -m envs.hardware.calibrate --print_board=board.png             # 1. print it (100% scale), check the squares
    python -m envs.hardware.calibrate --camera=realsense \\
        --board_origin=0.40,0.12 --board_yaw_deg=-90 --table_z=0.0 \\
        --workspace_centre=0.50,0.0 --resolution=200 --out=calibration.json   # 2. picture, fit, write
    python -m envs.hardware.calibrate --image=frame.png ...                 # or from a saved picture

Lay the board flat on the table. ``--board_origin`` is the base-frame position (metres) of its first
inner chessboard corner (the corner of the printed image's top-left square), ``--board_yaw_deg``
the direction of its first row (along the top edge, left to right): jog the gripper tip onto two
corners with the robot's guiding mode to read them off. With ``--robot=<FCI address>`` the arm is
first moved to the observation pose (franky). The fit's reprojection error is printed and stored;
``--preview`` writes the rectified workspace image with the detected corners, to check by eye.
"""

from __future__ import annotations

import argparse
import math
import sys

import numpy as np

from envs.hardware.calibration import CalibrationError, calibrate_charuco, charuco_board


def _pair(text: str, name: str) -> tuple[float, float]:
    try:
        a, b = (float(v) for v in text.split(","))
    except ValueError:
        raise CalibrationError(f"{name} must be two numbers 'x,y' in metres, got {text!r}") from None
    return a, b


def _size(text: str) -> tuple[int, int]:
    try:
        a, b = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise CalibrationError(f"--squares must look like 7x5, got {text!r}") from None
    return a, b


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m envs.hardware.calibrate", description=__doc__.split("\n\n")[0])
    ap.add_argument("--print_board", default="", help="write the board picture to print and stop")
    ap.add_argument("--dpi", type=int, default=300)
    ap.add_argument("--image", default="", help="a saved RGB picture taken at the observation pose")
    ap.add_argument("--camera", default="", help="opencv:<index>[:WxH] | realsense[:WxH]: take the picture now")
    ap.add_argument("--robot", default="", help="move this Franka to the observation pose first (franky)")
    ap.add_argument("--realtime_ignore", action="store_true")
    ap.add_argument("--board_origin", default="", help="x,y of the board's first inner corner, base frame, metres")
    ap.add_argument("--board_yaw_deg", type=float, default=0.0)
    ap.add_argument("--table_z", type=float, default=0.0, help="table top height in the base frame, metres")
    ap.add_argument("--workspace_centre", default="", help="x,y of the workspace centre, base frame, metres")
    ap.add_argument("--workspace_yaw_deg", type=float, default=0.0, help="direction of the image's right-hand axis")
    ap.add_argument("--workspace_size", type=float, default=0.33)
    ap.add_argument("--resolution", type=int, default=200)
    ap.add_argument("--squares", default="7x5", help="board squares, columns x rows")
    ap.add_argument("--square", type=float, default=0.04, help="square side, metres (measure the print)")
    ap.add_argument("--marker", type=float, default=0.03, help="marker side, metres")
    ap.add_argument("--out", default="calibration.json")
    ap.add_argument("--preview", default="", help="write the rectified workspace image here (PNG)")
    args = ap.parse_args(argv)
    try:
        return _run(args)
    except (CalibrationError, ValueError, OSError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2


def _run(args) -> int:
    import cv2

    squares = _size(args.squares)
    if args.print_board:
        board = charuco_board(squares, args.square, args.marker)
        px_per_m = args.dpi / 0.0254
        size = (int(round(squares[0] * args.square * px_per_m)), int(round(squares[1] * args.square * px_per_m)))
        cv2.imwrite(args.print_board, board.generateImage(size, marginSize=0))
        print(f"wrote {args.print_board}: {size[0]}x{size[1]} px at {args.dpi} dpi, squares {args.square * 1000:.0f} mm")
        return 0
    if not args.board_origin or not args.workspace_centre:
        raise CalibrationError("--board_origin and --workspace_centre are required (base-frame x,y in metres)")
    if bool(args.image) == bool(args.camera):
        raise CalibrationError("give exactly one of --image=<file> or --camera=<spec>")
    if args.robot:
        from envs.hardware.drivers import FrankyDriver

        outcome = FrankyDriver(args.robot, table_z=args.table_z, realtime_ignore=args.realtime_ignore).home()
        if outcome[0] != "ok":
            raise CalibrationError(f"could not reach the observation pose: {outcome}")
    if args.image:
        bgr = cv2.imread(args.image, cv2.IMREAD_COLOR)
        if bgr is None:
            raise CalibrationError(f"cannot read the picture {args.image!r}")
        frame = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    else:
        from envs.hardware.cameras import make_camera

        camera = make_camera(args.camera)
        frame = camera.capture()
        camera.close()
    calibration = calibrate_charuco(
        frame, board_origin=_pair(args.board_origin, "--board_origin"), board_yaw=math.radians(args.board_yaw_deg),
        table_z=args.table_z, resolution=args.resolution, workspace_centre=_pair(args.workspace_centre, "--workspace_centre"),
        workspace_yaw=math.radians(args.workspace_yaw_deg), workspace_size=args.workspace_size,
        squares=squares, square=args.square, marker=args.marker,
    )
    path = calibration.save(args.out)
    print(
        f"wrote {path}: {calibration.method}; reprojection error {calibration.reprojection_error_mm:.2f} mm "
        f"({calibration.reprojection_error_px:.2f} px) on the {frame.shape[1]}x{frame.shape[0]} frame; "
        f"observations {calibration.resolution}x{calibration.resolution} px over {calibration.workspace_size} m"
    )
    if calibration.reprojection_error_mm > 3.0:
        print("warning: over 3 mm: check the board is flat, fully in view, and its origin and yaw", file=sys.stderr)
    if args.preview:
        rect = calibration.rectify(frame)
        cv2.imwrite(args.preview, cv2.cvtColor(np.ascontiguousarray(rect), cv2.COLOR_RGB2BGR))
        print(f"wrote {args.preview}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
