"""Pictures of what the stand-in's camera sees: colour, depth and labels side by side."""

from __future__ import annotations

import numpy as np

# A fixed palette: background dark grey, objects in distinct colours, the robot light grey.
_PALETTE = np.array(
    [[40, 40, 40], [230, 60, 50], [60, 180, 80], [70, 110, 230], [240, 170, 40], [170, 80, 200],
     [40, 200, 200], [200, 200, 60]], dtype=np.uint8)
ROBOT_COLOUR = np.array([200, 200, 200], dtype=np.uint8)


def colourise_depth(depth: np.ndarray, near: float | None = None, far: float | None = None) -> np.ndarray:
    """Depth in metres to an RGB image (near = bright); invalid (0) pixels black."""
    import cv2

    valid = depth > 0
    if not np.any(valid):
        return np.zeros((*depth.shape, 3), np.uint8)
    lo = near if near is not None else float(np.percentile(depth[valid], 1))
    hi = far if far is not None else float(np.percentile(depth[valid], 99))
    scaled = np.clip((depth - lo) / max(hi - lo, 1e-6), 0, 1)
    img = cv2.applyColorMap((255 * (1 - scaled)).astype(np.uint8), cv2.COLORMAP_TURBO)[..., ::-1]
    img[~valid] = 0
    return np.ascontiguousarray(img)


def colourise_labels(labels: np.ndarray, robot_label: int = 255) -> np.ndarray:
    out = _PALETTE[np.clip(labels, 0, None) % len(_PALETTE)]
    out[labels == robot_label] = ROBOT_COLOUR
    return out


def side_by_side(*images: np.ndarray) -> np.ndarray:
    h = max(i.shape[0] for i in images)
    padded = [np.pad(i, ((0, h - i.shape[0]), (0, 0), (0, 0))) for i in images]
    return np.concatenate(padded, axis=1)


def save_png(path: str, image: np.ndarray) -> None:
    from PIL import Image

    Image.fromarray(np.ascontiguousarray(image)).save(path)
