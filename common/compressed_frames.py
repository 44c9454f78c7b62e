"""Camera frames for the field link: an RgbdFrame downsampled to `width` (colour area-averaged, depth
nearest, so every depth pixel is a real return or a real hole), colour as JPEG and depth as a lossless
16-bit PNG, and back. The camera's intrinsics are scaled with the image, pixel centres at integer
coordinates, so a frame labelled at the small size projects to the same ground as the full one."""
from __future__ import annotations

import cv2
import numpy as np

from common.geometry import nearest_pixels
from common.messages import CompressedRgbd, Header, RgbdFrame


class FrameDecodeError(ValueError):
    """A compressed frame whose images cannot be decoded or do not fit its camera."""


def compress(frame: RgbdFrame, width: int, jpeg_quality: int = 90) -> CompressedRgbd:
    h, w = frame.depth.shape
    width = min(width, w)
    height = max(1, round(h * width / w))
    rgb = cv2.resize(np.ascontiguousarray(frame.rgb), (width, height), interpolation=cv2.INTER_AREA)
    rows, cols = nearest_pixels(h, w, height, width)
    depth = np.ascontiguousarray(np.asarray(frame.depth, np.uint16)[np.ix_(rows, cols)])
    ok1, jpeg = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
    ok2, png = cv2.imencode(".png", depth, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not (ok1 and ok2):
        raise RuntimeError("frame encoding failed")
    camera = frame.camera.scaled(width, height)
    return CompressedRgbd(header=Header(stamp=frame.stamp, frame_id=frame.header.frame_id), rgb_jpeg=jpeg.tobytes(),
                          depth_png=png.tobytes(), depth_scale=frame.depth_scale, camera=camera,
                          T_base_camera=frame.T_base_camera)


def decompress(msg: CompressedRgbd) -> RgbdFrame:
    bgr = cv2.imdecode(np.frombuffer(msg.rgb_jpeg, np.uint8), cv2.IMREAD_COLOR)
    depth = cv2.imdecode(np.frombuffer(msg.depth_png, np.uint8), cv2.IMREAD_UNCHANGED)
    if bgr is None or depth is None:
        raise FrameDecodeError("the frame's JPEG or PNG cannot be decoded")
    size = (msg.camera.height, msg.camera.width)
    if bgr.shape[:2] != size or depth.shape != size or depth.dtype != np.uint16:
        raise FrameDecodeError(f"images {bgr.shape[:2]} and {depth.shape} {depth.dtype} do not fit the camera's "
                               f"{msg.camera.width}x{msg.camera.height} (16-bit depth)")
    return RgbdFrame(header=Header(stamp=msg.stamp, frame_id=msg.header.frame_id),
                     rgb=cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), depth=depth, depth_scale=msg.depth_scale,
                     camera=msg.camera, T_base_camera=msg.T_base_camera)
