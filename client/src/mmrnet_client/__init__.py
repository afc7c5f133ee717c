"""Typed Python client of the MMRNet segmentation service.

from mmrnet_client import Client

with Client("http://127.0.0.1:8000") as mmrnet:
    result = mmrnet.segment("rgb.png", "depth.png", intrinsics={"fx": 286.0, "fy": 286.0,
                                                                 "cx": 159.5, "cy": 119.5})
    pick = result.next_pick  # the object to pick now, or None
"""

from mmrnet_client.client import Client, retry_after_s
from mmrnet_client.encoding import decode_rle, npy_depth, png_rgb
from mmrnet_client.errors import (
    InputRejected,
    MMRNetError,
    NotFound,
    Overloaded,
    ServiceTimeout,
    ServiceUnavailable,
    Unauthorized,
)
from mmrnet_client.types import (
    DetectedObject,
    ObjectGeometry,
    PickPoint,
    RobotFrame,
    SegmentResult,
)

__all__ = [
    "Client",
    "DetectedObject",
    "InputRejected",
    "MMRNetError",
    "NotFound",
    "ObjectGeometry",
    "Overloaded",
    "PickPoint",
    "RobotFrame",
    "SegmentResult",
    "ServiceTimeout",
    "ServiceUnavailable",
    "Unauthorized",
    "decode_rle",
    "npy_depth",
    "png_rgb",
    "retry_after_s",
]
