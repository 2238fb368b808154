"""The forward depth camera (paper §III-B, docs/design.md §1.4).

256x144 like AirSim, horizontal FOV 90°, near 0.1 m, far 20 m (our choice). PyBullet's depth
buffer is non-linear; metric depth is `far*near / (far - (far-near)*buf)`, resized to 80x80
with OpenCV's INTER_AREA and quantised to uint8 over [0, far]. The "fast" mode renders 80x80
directly with the same 16:9 projection (non-square pixels): about 5x cheaper, not the default.
The "wide" mode renders 80x80 with a 120° horizontal field of view (`common.spec.CAMERAS`);
"wide-min" renders that view 240 pixels wide and keeps the nearest depth of each 3 side by
side, so that a column thinner than a frame pixel is not missed between pixel centres.

`corrupt` adds what a real depth camera gives, on request (the env's `depth_noise` and
`dropout`, off by default): Gaussian noise proportional to depth, and pixels with no return.
A pixel with no return reads as FAR (255), the code the frame already has for "nothing within
range", never 0 (which would mean an obstacle touching the lens).
"""

from __future__ import annotations

import cv2
import numpy as np
import pybullet as p

from common.spec import CAMERA_SIZE, CAMERAS, DEPTH_RANGE_M, FRAME_SIZE, NEAR_M, check_camera

WIDTH, HEIGHT = CAMERA_SIZE
NEAR, FAR = NEAR_M, DEPTH_RANGE_M
IMAGE_RATIO = WIDTH / HEIGHT


def metric_depth(buffer: np.ndarray) -> np.ndarray:
    """PyBullet's non-linear depth buffer in [0, 1] -> metres along the optical axis."""
    return FAR * NEAR / (FAR - (FAR - NEAR) * buffer)


def quantise(depth_m: np.ndarray) -> np.ndarray:
    """Metres -> uint8 over [0, FAR] (255 = FAR or beyond)."""
    return (np.minimum(depth_m, FAR) * (255.0 / FAR) + 0.5).astype(np.uint8)


def corrupt(depth_m: np.ndarray, rng: np.random.Generator, noise: float = 0.0,
            dropout: float = 0.0) -> np.ndarray:
    """Metric depth as a real sensor reads it: each pixel with a return (nearer than FAR)
    gets Gaussian noise of standard deviation `noise` x its depth (kept >= NEAR), then each
    pixel independently has no return (reads FAR) with probability `dropout`. Draws from
    `rng` only what is switched on, noise first."""
    out = depth_m
    if noise > 0:
        jitter = rng.standard_normal(depth_m.shape).astype(np.float32) * np.float32(noise)
        noisy = np.maximum(depth_m * (1 + jitter), np.float32(NEAR))
        out = np.where(depth_m < FAR, noisy, depth_m)
    if dropout > 0:
        out = np.where(rng.random(depth_m.shape) < dropout, np.float32(FAR), out)
    return out


def min_reduce(depth_m: np.ndarray) -> np.ndarray:
    """(ky*80, kx*80) metric depth -> (80, 80): each ky x kx block's nearest depth."""
    h, w = depth_m.shape
    ky, kx = h // FRAME_SIZE, w // FRAME_SIZE
    if (h, w) != (ky * FRAME_SIZE, kx * FRAME_SIZE) or not ky * kx:
        raise ValueError(f"min_reduce needs multiples of {FRAME_SIZE} px, not {w}x{h}")
    return depth_m.reshape(FRAME_SIZE, ky, FRAME_SIZE, kx).min(axis=(1, 3))


def to_metres(frame: np.ndarray) -> np.ndarray:
    """Inverse of `quantise` (to within FAR/255 = 7.8 cm)."""
    return frame.astype(np.float32) * (FAR / 255.0)


class DepthCamera:
    """Renders the drone's forward view and returns an 80x80 uint8 depth frame."""

    def __init__(self, client: int, mode: str = "default") -> None:
        spec = CAMERAS[check_camera(mode)]
        self.client, self.mode = client, mode
        self.size = spec.image_px
        self._reduce = spec.reduce
        self._projection = p.computeProjectionMatrixFOV(spec.vfov_deg, IMAGE_RATIO, NEAR, FAR)
        self.last_rgb: np.ndarray | None = None

    def render_metric(self, eye: tuple[float, float, float], forward: tuple[float, float, float],
                      up: tuple[float, float, float]) -> np.ndarray:
        """Metric depth (H, W) float32 at the render resolution."""
        target = (eye[0] + forward[0], eye[1] + forward[1], eye[2] + forward[2])
        view = p.computeViewMatrix(eye, target, up, physicsClientId=self.client)
        w, h = self.size
        _, _, rgb, depth, _ = p.getCameraImage(
            w, h, view, self._projection, renderer=p.ER_TINY_RENDERER,
            flags=p.ER_NO_SEGMENTATION_MASK, physicsClientId=self.client)
        self.last_rgb = rgb
        return metric_depth(np.asarray(depth, dtype=np.float32).reshape(h, w))

    def frame(self, eye: tuple[float, float, float], forward: tuple[float, float, float],
              up: tuple[float, float, float]) -> np.ndarray:
        """The 80x80 uint8 frame the network sees."""
        return quantise(self.frame_metric(eye, forward, up))

    def frame_metric(self, eye: tuple[float, float, float], forward: tuple[float, float, float],
                     up: tuple[float, float, float]) -> np.ndarray:
        """The 80x80 frame in metres, before quantisation."""
        depth = self.render_metric(eye, forward, up)
        if depth.shape == (FRAME_SIZE, FRAME_SIZE):
            return depth
        if self._reduce == "min":
            return min_reduce(depth)
        return cv2.resize(depth, (FRAME_SIZE, FRAME_SIZE), interpolation=cv2.INTER_AREA)
