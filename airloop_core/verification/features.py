"""Local features of one keyframe: keypoints, descriptors and the depth at each keypoint.

Extracted once per keyframe and kept in the keyframe database instead of the
image. Detection runs on the image resized to ``detect_width`` pixels wide
(small camera images are upsampled so ORB's 31-pixel patches fit; large ones
downsampled to bound the cost), but keypoints are stored in the ORIGINAL
image's pixel frame, so the camera's own intrinsics K apply to them. They are raw
pixels, as detected: with lens distortion the verifier undistorts them, while the
depth and colour of a keypoint are read here at its raw pixel (the depth image is
registered to the raw colour image). With a depth image, a bounded sample of it
(``depth_registration``) is kept too: the geometry a place keeps when its
appearance changes.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .depth_registration import SAMPLE_COLUMNS, depth_samples

__all__ = ["FeatureConfig", "LocalFeatures", "FeatureExtractor", "depth_metres", "KINDS", "MAX_CLOUD_POINTS",
           "OPTIONAL_ARRAYS"]

KINDS = ("orb", "sift")
_DESC = {"orb": (32, np.uint8), "sift": (128, np.float32)}
OPTIONAL_ARRAYS = ("depth", "colours", "white", "cloud")  # what to_arrays writes only when present
MAX_CLOUD_POINTS = 8192  # bound of a keyframe's depth sample (what the keyframe database keeps)


@dataclass(frozen=True)
class FeatureConfig:
    """How features are extracted.

    kind: 'orb' (binary, Hamming) or 'sift' (float, L2).
    n_features: most keypoints kept per keyframe.
    detect_width: width (pixels) of the image the detector sees; None = the image's own.
    depth_edge_ratio: a keypoint's depth is dropped (NaN) when its 3x3 neighbourhood
      spans more than this fraction of its value (an occlusion edge: the corner's
      depth is ambiguous there).
    cloud_points: most depth samples kept per keyframe for depth registration (0: none; needs a
      depth image); cloud_max_depth_m: farther depth (sky planes) is not sampled.
    """

    kind: str = "orb"
    n_features: int = 500
    detect_width: int | None = 320
    depth_edge_ratio: float = 0.1
    cloud_points: int = 1024
    cloud_max_depth_m: float = 20.0

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"feature kind must be one of {KINDS}, got {self.kind!r}")
        if isinstance(self.n_features, bool) or not isinstance(self.n_features, (int, np.integer)) \
                or self.n_features < 8:
            raise ValueError(f"n_features must be an integer >= 8, got {self.n_features!r}")
        if self.detect_width is not None and (not isinstance(self.detect_width, (int, np.integer))
                                              or not 32 <= self.detect_width <= 4096):
            raise ValueError(f"detect_width must be None or an integer in 32..4096, got {self.detect_width!r}")
        if not (np.isfinite(self.depth_edge_ratio) and self.depth_edge_ratio > 0):
            raise ValueError(f"depth_edge_ratio must be > 0, got {self.depth_edge_ratio!r}")
        if isinstance(self.cloud_points, bool) or not isinstance(self.cloud_points, (int, np.integer)) \
                or not (self.cloud_points == 0 or 16 <= self.cloud_points <= MAX_CLOUD_POINTS):
            raise ValueError(f"cloud_points must be 0 or an integer in 16..{MAX_CLOUD_POINTS}, got {self.cloud_points!r}")
        if not (np.isfinite(self.cloud_max_depth_m) and self.cloud_max_depth_m > 0):
            raise ValueError(f"cloud_max_depth_m must be > 0, got {self.cloud_max_depth_m!r}")


@dataclass(frozen=True)
class LocalFeatures:
    """One keyframe's features (small: no image).

    keypoints: float32 (N, 2) pixel (u, v) in the original image.
    descriptors: (N, 32) uint8 for ORB, (N, 128) float32 for SIFT.
    depth: float32 (N,) metres along the optical axis, NaN where unknown; None
      when the keyframe had no depth image.
    image_size: (height, width) of the original image.
    colours: uint8 (N, 3) mean RGB of each keypoint's 3x3 neighbourhood, and
    white: float32 (3,) the image's median RGB (its white balance); both None
      for grey images. ORB/SIFT see grey only: colour tells apart look-alike
      structures painted differently.
    cloud: float32 (M, 5) depth samples [u, v, z, dz/du, dz/dv] (``depth_registration``), M <=
      ``MAX_CLOUD_POINTS``, pixels of the original image; None without depth or when not built.
    """

    kind: str
    keypoints: np.ndarray
    descriptors: np.ndarray
    image_size: tuple
    depth: np.ndarray | None = None
    colours: np.ndarray | None = None
    white: np.ndarray | None = None
    cloud: np.ndarray | None = None

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"features kind must be one of {KINDS}, got {self.kind!r}")
        kp = np.asarray(self.keypoints)
        if kp.ndim != 2 or kp.shape[1] != 2 or kp.dtype != np.float32:
            raise ValueError(f"keypoints must be float32 (N, 2), got {kp.dtype} {kp.shape}")
        width, dtype = _DESC[self.kind]
        d = np.asarray(self.descriptors)
        if d.shape != (len(kp), width) or d.dtype != dtype:
            raise ValueError(f"{self.kind} descriptors must be {np.dtype(dtype).name} ({len(kp)}, {width}), "
                             f"got {d.dtype} {d.shape}")
        if self.depth is not None:
            z = np.asarray(self.depth)
            if z.shape != (len(kp),) or z.dtype != np.float32:
                raise ValueError(f"depth must be float32 ({len(kp)},), got {z.dtype} {z.shape}")
        if (self.colours is None) != (self.white is None):
            raise ValueError("colours and white must be given together")
        if self.colours is not None:
            col = np.asarray(self.colours)
            if col.shape != (len(kp), 3) or col.dtype != np.uint8:
                raise ValueError(f"colours must be uint8 ({len(kp)}, 3), got {col.dtype} {col.shape}")
            wb = np.asarray(self.white)
            if wb.shape != (3,) or wb.dtype != np.float32:
                raise ValueError(f"white must be float32 (3,), got {wb.dtype} {wb.shape}")
        if self.cloud is not None:
            cl = np.asarray(self.cloud)
            if cl.ndim != 2 or cl.shape[1] != SAMPLE_COLUMNS or cl.dtype != np.float32 \
                    or len(cl) > MAX_CLOUD_POINTS:
                raise ValueError(f"cloud must be float32 (M <= {MAX_CLOUD_POINTS}, {SAMPLE_COLUMNS}), "
                                 f"got {cl.dtype} {cl.shape}")
        try:
            h, w = (int(v) for v in self.image_size)
        except (TypeError, ValueError):
            raise ValueError(f"image_size must be (height, width), got {self.image_size!r}") from None
        if h <= 0 or w <= 0:
            raise ValueError(f"image_size must be positive, got {self.image_size!r}")
        object.__setattr__(self, "image_size", (h, w))

    def __len__(self) -> int:
        return len(self.keypoints)

    @property
    def has_depth(self) -> bool:
        return self.depth is not None

    @property
    def valid_depth(self) -> np.ndarray:
        """bool (N,): keypoints with a usable depth (all False without a depth image)."""
        if self.depth is None:
            return np.zeros(len(self), bool)
        return np.isfinite(self.depth) & (self.depth > 0)

    @property
    def nbytes(self) -> int:
        """Bytes of the arrays held (what the keyframe database stores)."""
        return int(sum(a.nbytes for a in (self.keypoints, self.descriptors, self.depth, self.colours, self.white,
                                          self.cloud) if a is not None))

    def to_arrays(self) -> dict:
        """Plain numpy arrays (``np.savez``-able, no pickle) that ``from_arrays`` restores."""
        out = {"kind": np.array(self.kind), "keypoints": self.keypoints, "descriptors": self.descriptors,
               "image_size": np.array(self.image_size, np.int64)}
        for name in OPTIONAL_ARRAYS:
            if getattr(self, name) is not None:
                out[name] = getattr(self, name)
        return out

    @classmethod
    def from_arrays(cls, arrays) -> "LocalFeatures":
        missing = [k for k in ("kind", "keypoints", "descriptors", "image_size") if k not in arrays]
        if missing:
            raise KeyError(f"feature arrays lack {missing}")
        opt = {k: np.asarray(arrays[k]) for k in OPTIONAL_ARRAYS if k in arrays}
        return cls(kind=str(np.asarray(arrays["kind"])), keypoints=np.asarray(arrays["keypoints"]),
                   descriptors=np.asarray(arrays["descriptors"]), image_size=tuple(np.asarray(arrays["image_size"])),
                   **opt)


def depth_metres(depth) -> np.ndarray:
    """float32 metres of a depth image: float input is metres, uint16 is millimetres (0 = none).

    Invalid values (NaN, inf, <= 0) become NaN.
    """
    d = np.asarray(depth)
    if d.ndim != 2:
        raise ValueError(f"depth must be a 2-D image (H, W), got shape {d.shape}")
    if d.dtype == np.uint16:
        m = d.astype(np.float32) / 1000.0
    elif np.issubdtype(d.dtype, np.floating):
        m = d.astype(np.float32, copy=True)
    else:
        raise ValueError(f"depth must be float metres or uint16 millimetres, got dtype {d.dtype}")
    m[~(np.isfinite(m) & (m > 0))] = np.nan
    return m


class FeatureExtractor:
    """``extract(image, depth=None) -> LocalFeatures`` with one OpenCV detector."""

    def __init__(self, config: FeatureConfig | None = None):
        self.config = config if config is not None else FeatureConfig()
        c = self.config
        if c.kind == "orb":
            # Small edge threshold: the synthetic/robot images are small and corners near
            # the border still carry geometry.
            self._det = cv2.ORB_create(nfeatures=c.n_features, scaleFactor=1.2, nlevels=6, edgeThreshold=15,
                                       patchSize=31, fastThreshold=10)
        else:
            self._det = cv2.SIFT_create(nfeatures=c.n_features)

    def extract(self, image, depth=None) -> LocalFeatures:
        img = np.asarray(image)
        if img.ndim == 3 and img.shape[2] == 3:
            grey = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY)
        elif img.ndim == 3 and img.shape[2] == 1:
            grey = img[:, :, 0]
        elif img.ndim == 2:
            grey = img
        else:
            raise ValueError(f"image must be (H, W, 3) RGB or (H, W) grey, got shape {img.shape}")
        if grey.dtype != np.uint8:
            raise ValueError(f"image must be uint8, got {grey.dtype}")
        h, w = grey.shape
        if h < 8 or w < 8:
            raise ValueError(f"image too small for features: {(h, w)}")
        z = None
        if depth is not None:
            z = depth_metres(depth)
            if z.shape != (h, w):
                raise ValueError(f"depth shape {z.shape} differs from the image's {(h, w)}")
        c = self.config
        scale = 1.0 if c.detect_width is None else c.detect_width / w
        work = grey if scale == 1.0 else cv2.resize(
            grey, (int(round(w * scale)), max(8, int(round(h * scale)))),
            interpolation=cv2.INTER_LINEAR if scale > 1 else cv2.INTER_AREA)
        sx, sy = w / work.shape[1], h / work.shape[0]
        kps, desc = self._det.detectAndCompute(np.ascontiguousarray(work), None)
        width, dtype = _DESC[c.kind]
        if desc is None or not kps:
            pts = np.zeros((0, 2), np.float32)
            desc = np.zeros((0, width), dtype)
        else:
            # pixel centres at integers in both images: u = (u' + 0.5) sx - 0.5
            pts = np.array([k.pt for k in kps], np.float64)
            pts = np.stack([(pts[:, 0] + 0.5) * sx - 0.5, (pts[:, 1] + 0.5) * sy - 0.5], 1).astype(np.float32)
            desc = np.ascontiguousarray(desc, dtype=dtype)
        kdepth = None if z is None else self._sample_depth(z, pts)
        colours = white = None
        if img.ndim == 3 and img.shape[2] == 3:
            if img.dtype != np.uint8:
                raise ValueError(f"image must be uint8, got {img.dtype}")
            blur = cv2.blur(np.ascontiguousarray(img), (3, 3))
            u = np.clip(np.rint(pts[:, 0]).astype(np.int64), 0, w - 1)
            v = np.clip(np.rint(pts[:, 1]).astype(np.int64), 0, h - 1)
            colours = np.ascontiguousarray(blur[v, u], np.uint8).reshape(-1, 3)
            white = np.median(img[::4, ::4].reshape(-1, 3), axis=0).astype(np.float32)
        cloud = None
        if z is not None and c.cloud_points:
            cloud = depth_samples(z, c.cloud_points, c.cloud_max_depth_m)
        return LocalFeatures(kind=c.kind, keypoints=pts, descriptors=desc, image_size=(h, w), depth=kdepth,
                             colours=colours, white=white, cloud=cloud)

    def _sample_depth(self, z: np.ndarray, pts: np.ndarray) -> np.ndarray:
        h, w = z.shape
        if len(pts) == 0:
            return np.zeros(0, np.float32)
        u = np.clip(np.rint(pts[:, 0]).astype(np.int64), 0, w - 1)
        v = np.clip(np.rint(pts[:, 1]).astype(np.int64), 0, h - 1)
        centre = z[v, u]
        du, dv = np.meshgrid(np.arange(-1, 2), np.arange(-1, 2))
        nb = z[np.clip(v[:, None] + dv.ravel(), 0, h - 1), np.clip(u[:, None] + du.ravel(), 0, w - 1)]
        with np.errstate(invalid="ignore"):
            spread = nb.max(1) - nb.min(1)  # NaN when any neighbour is unknown (flagged below)
            bad = ~np.isfinite(centre) | np.isnan(nb).any(1) | (spread > self.config.depth_edge_ratio * centre)
        out = centre.astype(np.float32, copy=True)
        out[bad] = np.nan
        return out
