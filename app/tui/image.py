"""Images in a terminal as half-block characters, and the maths to map clicks back to pixels.

Each cell shows two pixels stacked: the upper half block takes the top pixel as foreground and
the bottom pixel as background colour. This needs only a 24-bit colour terminal (no sixel or
kitty protocol), works over ssh and renders identically under Textual's test pilot.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from rich.color import Color
from rich.segment import Segment
from rich.style import Style
from textual.geometry import Size
from textual.strip import Strip
from textual.widget import Widget

UPPER_HALF = "\u2580"

# Colours of object labels 1..N in overlays (0 = background stays unpainted).
LABEL_COLOURS = np.array([[0, 0, 0], [255, 64, 64], [64, 160, 255], [255, 200, 0], [64, 220, 120],
                          [220, 90, 255], [255, 140, 60], [0, 230, 230]], dtype=np.uint8)


def depth_to_rgb(depth: np.ndarray, near: float | None = None, far: float | None = None) -> np.ndarray:
    """Colour-map depth (metres) for display; invalid (0, non-finite) pixels are black."""
    d = np.asarray(depth, dtype=np.float32)
    valid = np.isfinite(d) & (d > 0)
    if not valid.any():
        return np.zeros((*d.shape, 3), np.uint8)
    lo = float(np.percentile(d[valid], 1)) if near is None else near
    hi = float(np.percentile(d[valid], 99)) if far is None else far
    scaled = np.clip((np.where(valid, d, hi) - lo) / max(hi - lo, 1e-6), 0, 1)
    grey = (255 * (1 - scaled)).astype(np.uint8)  # near is bright
    bgr = cv2.applyColorMap(grey, cv2.COLORMAP_TURBO)
    out = bgr[..., ::-1].copy()
    out[~valid] = 0
    return out


def overlay_labels(rgb: np.ndarray, labels: np.ndarray | None, alpha: float = 0.5,
                   points: list[tuple[int, int, int]] | None = None) -> np.ndarray:
    """Blend label colours over an image and mark click points (+ green, - red)."""
    out = np.asarray(rgb, dtype=np.float32).copy()
    if labels is not None and labels.shape == out.shape[:2]:
        lab = np.asarray(labels)
        m = lab > 0
        colours = LABEL_COLOURS[np.clip(lab, 0, len(LABEL_COLOURS) - 1)].astype(np.float32)
        out[m] = (1 - alpha) * out[m] + alpha * colours[m]
    img = out.clip(0, 255).astype(np.uint8)
    for x, y, positive in points or []:
        colour = (0, 255, 0) if positive else (255, 0, 0)
        cv2.drawMarker(img, (int(x), int(y)), colour, cv2.MARKER_CROSS, max(3, img.shape[1] // 30), 1)
    return img


@dataclass(frozen=True)
class Fit:
    """How an image of (h, w) pixels is drawn into a widget: scale and offset in cells."""

    cols: int
    rows: int
    off_x: int
    off_y: int
    scale: float  # image pixels per drawn pixel (a cell is 1 x 2 drawn pixels)
    width: int
    height: int

    def to_pixel(self, cx: int, cy: int) -> tuple[int, int] | None:
        """Cell (cx, cy) in widget coordinates -> image pixel (x, y), or None if outside the image."""
        x, y = cx - self.off_x, cy - self.off_y
        if not (0 <= x < self.cols and 0 <= y < self.rows):
            return None
        px = int((x + 0.5) * self.scale)
        py = int((2 * y + 1) * self.scale)  # a cell covers two drawn pixels: take its centre
        if not (0 <= px < self.width and 0 <= py < self.height):
            return None
        return px, py

    def to_cell(self, px: float, py: float) -> tuple[int, int]:
        """Image pixel -> the widget cell that shows it (the inverse of to_pixel, for tests and markers)."""
        return self.off_x + int(px / self.scale), self.off_y + int(py / (2 * self.scale))


def fit_image(h: int, w: int, cells_w: int, cells_h: int) -> Fit:
    """Largest aspect-preserving fit of an h x w image into cells_w x (2 * cells_h) drawn pixels."""
    if h <= 0 or w <= 0 or cells_w <= 0 or cells_h <= 0:
        return Fit(0, 0, 0, 0, 1.0, w, h)
    scale = max(w / cells_w, h / (2 * cells_h))
    cols = max(1, min(cells_w, int(w / scale)))
    rows = max(1, min(cells_h, int(h / (2 * scale))))
    return Fit(cols, rows, (cells_w - cols) // 2, (cells_h - rows) // 2, scale, w, h)


def half_block_rows(img: np.ndarray, cols: int, rows: int) -> list[list[Segment]]:
    """Resize to cols x 2*rows pixels and turn each row pair into half-block segments.

    Colours are quantised to 5 bits per channel and each distinct (top, bottom) pair gets one
    Style, built once: creating rich Styles is what costs, not the segments.
    """
    small = cv2.resize(np.ascontiguousarray(img), (cols, 2 * rows), interpolation=cv2.INTER_AREA)
    if small.ndim == 2:
        small = np.repeat(small[..., None], 3, axis=2)
    q = (small.astype(np.int64) >> 3) << 3
    packed = (q[..., 0] << 16) | (q[..., 1] << 8) | q[..., 2]  # (2*rows, cols) 24-bit colours
    pair = (packed[0::2] << 24) | packed[1::2]  # (rows, cols): top colour, bottom colour
    uniq, inverse = np.unique(pair, return_inverse=True)
    styles = []
    for key in uniq.tolist():
        top, bot = key >> 24, key & 0xFFFFFF
        styles.append(Style(color=Color.from_rgb(top >> 16, (top >> 8) & 255, top & 255),
                            bgcolor=Color.from_rgb(bot >> 16, (bot >> 8) & 255, bot & 255)))
    inverse = inverse.reshape(rows, cols)
    return [[Segment(UPPER_HALF, styles[k]) for k in row] for row in inverse.tolist()]


class ImageView(Widget):
    """Shows an RGB image scaled to the widget; `fit` maps mouse cells back to image pixels."""

    DEFAULT_CSS = """
    ImageView { width: 1fr; height: 1fr; min-width: 8; min-height: 4; }
    """

    def __init__(self, title: str = "", **kw) -> None:
        super().__init__(**kw)
        self.title = title
        self._img: np.ndarray | None = None
        self._rows: list[list[Segment]] = []
        self._fit = Fit(0, 0, 0, 0, 1.0, 0, 0)
        self._key: tuple = ()

    @property
    def image(self) -> np.ndarray | None:
        return self._img

    @property
    def fit(self) -> Fit:
        return self._fit

    def set_image(self, img: np.ndarray | None) -> None:
        self._img = None if img is None else np.asarray(img)
        self._key = ()
        self.refresh()

    def _prepare(self, size: Size) -> None:
        key = (size.width, size.height, id(self._img))
        if key == self._key:
            return
        self._key = key
        if self._img is None or self._img.size == 0:
            self._rows, self._fit = [], Fit(0, 0, 0, 0, 1.0, 0, 0)
            return
        h, w = self._img.shape[:2]
        self._fit = fit_image(h, w, size.width, size.height)
        self._rows = half_block_rows(self._img, self._fit.cols, self._fit.rows) if self._fit.cols else []

    def render_line(self, y: int) -> Strip:
        size = self.size
        self._prepare(size)
        f = self._fit
        r = y - f.off_y
        if not self._rows or not 0 <= r < len(self._rows):
            text = self.title if (y == 0 and self._img is None) else ""
            return Strip([Segment(text.ljust(size.width)[: size.width])])
        row = self._rows[r]
        pad_r = size.width - f.off_x - len(row)
        return Strip([Segment(" " * f.off_x), *row, Segment(" " * max(0, pad_r))])
