"""``poseflex segment DATASET|VIDEO --out DIR``: masks from colour images (SPEC section 6)."""

from __future__ import annotations

import sys


def register(top, groups) -> None:
    p = top.add_parser(
        "segment",
        help="segment the arm in a dataset's images or a video: DIR/masks/<frame>.png",
        description="Segment the arm in every image of a dataset folder (images/) or every frame of a "
        "video, and write a dataset of masks: DIR/masks/<frame>.png (8-bit, 0/255), scene.yaml, "
        "camera.yaml, segment.csv (frame,status,area_px: ok, no-arm or bad-frame: <frame>: <problem>) "
        "and poses.csv where the input has one. Any method reads the result.",
    )
    p.add_argument("input", metavar="DATASET|VIDEO", help="dataset folder with images/, or a video file")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument(
        "--scene", default=None, metavar="FILE", help="scene.yaml (required for a video; overrides the folder's)"
    )
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.set_defaults(func=segment_command)


def segment_command(args) -> int:
    from ..flex.model.scene import read_scene
    from ..flex.segment._files import segment_to_folder

    scene = read_scene(args.scene) if args.scene else None
    rows = segment_to_folder(
        args.input, args.out, scene=scene, progress=not args.no_progress, command="poseflex " + " ".join(args.argv)
    )
    ok = sum(r.status == "ok" for r in rows)
    print(f"segmented {ok} of {len(rows)} frames into {args.out}/masks", file=sys.stderr)
    return 0
