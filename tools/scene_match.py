"""``fieldroll scene-match``: where is this aerial image in a georeferenced reference (position, heading)?"""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = "register an aerial image against a georeferenced reference: position in pixels and world, heading"
EXAMPLE = ("fieldroll scene-match ../shared/data/scene_matching/georef_rasters_geoapi/UTM2GTIF.tiff uav.png "
           "--scale 0.4 --json")


def configure(p: argparse.ArgumentParser) -> None:
    from tools.common import positive_float

    # (brisk is the second paper's; vision.detectors does not offer it: OpenCV 5 moved it to the contrib build)
    from_methods = ("hybrid (default), sobel, prewitt, canny, mlp, surf, mser, harris, mineigen, fast, sift, orb; "
                    "brisk is listed in the comparison (fieldroll bench scene) but not offered by this build")
    p.add_argument("reference", type=Path, help="reference image: GeoTIFF, or any image with a world file")
    p.add_argument("image", type=Path, help="moving (camera) image, nadir")
    p.add_argument("--world", type=Path, default=None,
                   help="world file (.tfw/.jgw/.pgw/.wld: A, D, B, E, C, F); default: sidecar, else GeoTIFF tags")
    p.add_argument("--scale", type=positive_float, default=None,
                   help="reference px per moving px (moving GSD / reference GSD); default: same resolution")
    p.add_argument("--method", default="hybrid", help=f"one of: {from_methods}")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def run(args: argparse.Namespace) -> int:
    import cv2

    from tools.cli import UsageError
    from tools.common import print_json
    from vision.scene import METHODS, load_moving, load_reference, match_scene, scale_problem

    if args.method not in METHODS:
        raise UsageError(f"--method: unknown {args.method!r}; choose one of {', '.join(METHODS)}")
    cv2.setNumThreads(1)
    ref = load_reference(args.reference, world=args.world)
    moving = load_moving(args.image)
    problem = scale_problem(moving.shape, args.scale)
    if problem:
        raise UsageError(f"--scale: {problem}")
    res = match_scene(ref, moving, scale=args.scale, method=args.method)
    out = res.to_json()
    if args.json:
        print_json(out)
    elif res.ok:
        world = "no georeference" if res.world is None else f"world ({res.world[0]:.2f}, {res.world[1]:.2f})"
        rot_deg = round(out["rotation_deg"], 2) + 0.0  # (no "-0.00")
        print(f"{res.method}: centre at ({res.center_px[0]:.1f}, {res.center_px[1]:.1f}) px, {world}"
              f"{' ' + res.crs if res.crs else ''}, rotation {rot_deg:.2f} deg, scale {res.scale:.4f}, "
              f"score {res.score:.3g}, {out['time_ms']:.0f} ms")
    else:
        print(f"{res.method}: no match: {res.reason}")
    return 0 if res.ok else 1
