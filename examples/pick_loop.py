"""A pick loop as a cell's control software would run it, through the typed client.

    python examples/pick_loop.py                                  # the sample scene in the repo
    python examples/pick_loop.py --url http://127.0.0.1:8000 --data data/test-3d --scenes 5

``data/test-3d`` is the simulated split of the 3D check (docs/api.md), made with the ``train``
extra: ``mmrnet sim --out data/test-3d --split test --scenes 60 --seed 1``.

For each scene of a dataset in the ``mmrnet sim`` layout (``annotations.json`` with each image's
``intrinsics``, ``rgb/``, ``depth/``; the camera-to-world transform of the image, when recorded,
stands in for the cell's camera-to-robot calibration), it sends RGB + depth + intrinsics to the
service, takes ``pick_order[0]`` and prints where the gripper would go and why every other
object was skipped. It needs only the client (``pip install ./client``), not the service's code.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "client" / "src"))  # uninstalled

from mmrnet_client import Client, DetectedObject, MMRNetError, SegmentResult


def why_skipped(o: DetectedObject, result: SegmentResult) -> str:
    """Why the control software does not pick ``o`` now."""
    if not o.pick_safe:
        detail = f" (risk {o.risk:.2f})" if o.risk is not None else ""
        return f"{o.verdict}: {', '.join(o.reasons)}{detail}"
    if o.geometry is None:
        return f"no 3D: {result.geometry_unavailable}"
    if o.geometry.pick is None:
        return f"no pick point: {o.geometry.pick_unavailable}"
    return f"later: #{result.pick_order.index(o.id) + 1} in the pick order"


def describe_pick(o: DetectedObject, use_robot: bool) -> str:
    g = o.geometry
    assert g is not None and g.pick is not None
    p = g.pick
    if use_robot and g.robot is not None and g.robot.pick_point_m is not None:
        where, approach, frame = g.robot.pick_point_m, g.robot.approach, "robot"
    else:
        where, approach, frame = p.point_m, p.approach, "camera"
    fmt = lambda v: "[" + ", ".join(f"{x:+.3f}" for x in v) + "]"  # noqa: E731
    return (
        f"pick object {o.id} at {fmt(where)} m ({frame} frame), approach {fmt(approach)}, "
        f"cup clearance {p.clearance_m * 1000:.0f} mm, flatness {p.flatness_mm:.1f} mm, "
        f"risk {o.risk if o.risk is not None else 'n/a'}, "
        f"{g.valid_depth_fraction:.0%} valid depth"
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--url", default="http://127.0.0.1:8000")
    ap.add_argument("--api-key")
    ap.add_argument("--data", type=Path, default=Path("tests/data/sample"))
    ap.add_argument("--scenes", type=int, default=3)
    args = ap.parse_args()

    index = args.data / "annotations.json"
    if not index.is_file():  # a fresh clone has no data/: say how to make it
        ap.error(
            f"{index} not found: --data takes a dataset in the mmrnet sim layout, e.g. "
            f"tests/data/sample, or one made with `mmrnet sim --out {args.data} --split test "
            "--scenes 60 --seed 1`"
        )
    data = json.loads(index.read_text())
    with Client(args.url, api_key=args.api_key, timeout=30, max_retries=5) as mmrnet:
        for image in data["images"][: args.scenes]:
            rgb, depth = args.data / image["file_name"], args.data / image["depth_file_name"]
            transform = image.get("camera_to_world")  # stands in for camera-to-robot here
            print(f"\nscene {image['id']} ({rgb.name})")
            try:
                result = mmrnet.segment(
                    rgb, depth, intrinsics=image["intrinsics"], camera_to_robot=transform
                )
            except MMRNetError as exc:  # typed: the service's code says what to do
                print(f"  no answer: {exc.code}: {exc.message}")
                continue
            print(
                f"  mode {result.mode}, {len(result.objects)} objects, {result.n_unsafe} "
                f"unsafe, pick order {result.pick_order}"
            )
            pick = result.next_pick
            print(
                "  " + (describe_pick(pick, transform is not None) if pick else "nothing to pick")
            )
            for o in result.objects:
                if pick is None or o.id != pick.id:
                    print(f"    skip {o.id}: {why_skipped(o, result)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
