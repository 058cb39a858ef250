"""Photometric residuals of a frame's points against the previous well-tracked frame.

A depth fit cannot see some motions: in a deep hall whose view is a grazing floor, small furniture and
walls 5 m away (Kinect v1 noise there: 5 cm, beyond the 3 cm truncation), a lateral shift and a yaw
about a point about a metre ahead move almost no TSDF value. Tracked against a map fused at the true
poses, the search settled 1-1.8 cm and 0.5-1 degree along that valley, at a fitness as good as the
true pose's. The floor's texture sees that motion directly. Each point ``p`` of the frame (camera
frame, grey level ``g``) is carried by the candidate pose into the reference frame and compared with the
reference's (blurred) grey level there; points the reference does not see (outside its image, or
occluded: its depth differs by more than ``occlusion_band`` of the point's) are left out.

The residuals are frame-to-frame (the moving volume keeps no colour: that would cost a colour fusion of
every frame), so they pin the depth-blind directions relative to the previous frame while the TSDF fit
keeps every other direction on the model.
"""

from __future__ import annotations

import cv2
import numpy as np

from ..geometry import Intrinsics

LUMA = np.array([0.299, 0.587, 0.114], np.float32)
BLUR = 1.0
"""Gaussian blur (pixels) of both frames' grey levels: widens the basin of the image gradients."""


def grey(rgb: np.ndarray, blur: float = BLUR) -> np.ndarray:
    """[H, W] float32 grey levels in [0, 1] of a uint8 colour image, Gaussian-blurred by ``blur`` pixels."""
    g = (np.asarray(rgb, np.float32) @ LUMA) / 255.0
    return cv2.GaussianBlur(g, (0, 0), blur) if blur > 0 else g


class PhotometricReference:
    """A well-tracked frame's grey levels, their image gradient, its depth and its pose.

    ``image`` is the frame's :func:`grey` when the caller has it already (else it is computed from ``rgb``).
    """

    def __init__(self, rgb: np.ndarray, depth: np.ndarray, intr: Intrinsics, pose: np.ndarray,
                 occlusion_band: float = 0.05, image: np.ndarray | None = None):
        image = grey(rgb) if image is None else image
        gx = cv2.Sobel(image, cv2.CV_32F, 1, 0, ksize=3, scale=1 / 8)  # grey level per pixel
        gy = cv2.Sobel(image, cv2.CV_32F, 0, 1, ksize=3, scale=1 / 8)
        self.channels = cv2.merge([image, gx, gy])  # interleaved in 0.2 ms; np.stack(axis=-1) took 5.5 ms at 640x480
        """[H, W, 3] float32: grey level and its image gradient (d/du, d/dv)."""
        self.depth = np.asarray(depth, np.float32)
        self.intr = intr
        self.rotation_t = np.asarray(pose, np.float64)[:3, :3].T
        self.position = np.asarray(pose, np.float64)[:3, 3]
        self.occlusion_band = occlusion_band
