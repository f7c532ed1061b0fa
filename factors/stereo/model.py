"""The visual model of the small robots: automatic learning (seed 001, section 2.1) and its file.

Learning from P images of a sample robot on a fixed background:
1. background subtraction (OpenCV MOG2 fed the empty background, learning rate 0; its shadow label
   is dropped, so the robot's shadow on the floor is not learnt as robot), morphology, the largest
   connected component = the robot's mask;
2. hue (circular) and saturation mean / std over every robot pixel of the set;
3. the shape vector SV_i of each mask (descriptors.shape_vector);
4. hue (rotated so the mean hue is 90, descriptors.hue_offset) and saturation eigenspaces of the
   scale- and brightness-normalised images (eigenspace.Eigenspace, K components each) and the
   P learning projections h_i, s_i.
Thresholds come from the set's own statistics: T = margin * max_i (distance of item i to its nearest
other item) for T_SDF, T_hue and T_satur (eigenspace coordinates). The shape distance is Euclidean
on descriptors divided by their spread over the set (`shape_scale`): raw, the area ratio [%] spans
ten times the range of the two others and the distance would be blind to circularity and aspect.

File: `<stem>.npz` (arrays) + `<stem>.json` (scalars, provenance). `load_model` refuses a missing,
empty or inconsistent pair with ModelFileError.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from fleetloc.factors.errors import FleetlocError, ValidationError
from fleetloc.factors.stereo.descriptors import circular_hue_stats, hue_offset, shape_vector, to_hsv
from fleetloc.factors.stereo.eigenspace import Eigenspace, leave_one_out_distances, nearest_distances, normalised_vector

MODEL_VERSION = 1


class ModelFileError(FleetlocError):
    """A model file is missing, empty or inconsistent."""


@dataclass(frozen=True)
class LearningConfig:
    k: int = 8                      # eigenvectors per colour band
    patch_px: int = 32              # scale-normalised image side
    margin: float = 1.5             # T = margin * max leave-one-out nearest-neighbour distance
    colour_k: float = 3.0           # colour thresholds: mean +- colour_k * std
    min_value: int = 12             # V below this has no meaningful hue (8-bit)
    bg_var_threshold: float = 64.0  # MOG2 squared Mahalanobis threshold
    min_area_px: int = 30


@dataclass(frozen=True)
class RobotModel:
    hue_mean: float
    hue_std: float
    sat_mean: float
    sat_std: float
    shape_vectors: np.ndarray       # (P, 3)
    shape_scale: np.ndarray         # (3,) std of each descriptor over the set: SDF is taken on SV / scale
    hue_space: Eigenspace
    sat_space: Eigenspace
    hue_coords: np.ndarray          # (P, K)
    sat_coords: np.ndarray          # (P, K)
    t_sdf: float
    t_hue: float
    t_satur: float
    config: LearningConfig = LearningConfig()

    @property
    def n_images(self) -> int:
        return int(self.shape_vectors.shape[0])

    def shape_distance(self, sv: np.ndarray) -> float:
        """min_i |SV_l - SV_i| on scaled descriptors (eq. (3))."""
        return float(nearest_distances(sv / self.shape_scale, self.shape_vectors / self.shape_scale)[0])

    def hue_vector(self, hsv: np.ndarray, mask: np.ndarray) -> np.ndarray:
        return normalised_vector(hue_offset(hsv[..., 0], self.hue_mean), mask, self.config.patch_px)

    def sat_vector(self, hsv: np.ndarray, mask: np.ndarray) -> np.ndarray:
        return normalised_vector(hsv[..., 1], mask, self.config.patch_px)


def _largest_component(mask: np.ndarray) -> np.ndarray:
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if n <= 1:
        return np.zeros(mask.shape, dtype=bool)
    best = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    return labels == best


def background_model(backgrounds: list[np.ndarray], config: LearningConfig) -> cv2.BackgroundSubtractorMOG2:
    """OpenCV MOG2 (with shadow detection) trained on frames of the empty fixed background."""
    if not backgrounds:
        raise ValidationError("backgrounds", 0, "need at least one frame of the empty background")
    sub = cv2.createBackgroundSubtractorMOG2(history=len(backgrounds), varThreshold=config.bg_var_threshold,
                                             detectShadows=True)
    for bg in backgrounds:
        sub.apply(cv2.cvtColor(bg, cv2.COLOR_RGB2BGR))
    return sub


def foreground_mask(image_rgb: np.ndarray, sub: cv2.BackgroundSubtractorMOG2) -> np.ndarray:
    """The sample robot's mask by background subtraction (MOG2 shadows dropped) + morphology."""
    fg = sub.apply(cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR), learningRate=0.0) == 255
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))
    fg = cv2.morphologyEx(fg.astype(np.uint8), cv2.MORPH_OPEN, kernel)
    fg = cv2.morphologyEx(fg, cv2.MORPH_CLOSE, kernel)
    return _largest_component(fg > 0)


def learn_model(images: list[np.ndarray], backgrounds: list[np.ndarray],
                config: LearningConfig = LearningConfig()) -> RobotModel:
    """Learn the robot model from `images` (HxWx3 uint8 RGB, one robot each) over the fixed background
    seen in `backgrounds` (frames of the empty scene from the same camera)."""
    if len(images) < 3:
        raise ValidationError("images", len(images), "need at least 3 learning images")
    shapes = {im.shape for im in list(images) + list(backgrounds)}
    if len(shapes) != 1:
        raise ValidationError("images", sorted(shapes), "learning images and backgrounds must share one shape")
    sub = background_model(backgrounds, config)
    masks, hsvs = [], []
    for i, img in enumerate(images):
        m = foreground_mask(img, sub)
        if m.sum() < config.min_area_px:
            raise ValidationError(f"images[{i}]", int(m.sum()), "background subtraction found no robot")
        masks.append(m)
        hsvs.append(to_hsv(img))
    hue_all = np.concatenate([h[..., 0][m] for h, m in zip(hsvs, masks)])
    sat_all = np.concatenate([h[..., 1][m] for h, m in zip(hsvs, masks)]).astype(float)
    hue_mean, hue_std = circular_hue_stats(hue_all)
    sv = np.array([shape_vector(m) for m in masks])
    scale = np.maximum(sv.std(axis=0), 1e-6)
    k = min(config.k, len(images) - 1)
    hue_vecs = np.array([normalised_vector(hue_offset(h[..., 0], hue_mean), m, config.patch_px)
                         for h, m in zip(hsvs, masks)])
    sat_vecs = np.array([normalised_vector(h[..., 1], m, config.patch_px) for h, m in zip(hsvs, masks)])
    hue_space, sat_space = Eigenspace.fit(hue_vecs, k), Eigenspace.fit(sat_vecs, k)
    hue_coords, sat_coords = hue_space.project(hue_vecs), sat_space.project(sat_vecs)
    return RobotModel(
        hue_mean=hue_mean, hue_std=hue_std, sat_mean=float(sat_all.mean()), sat_std=float(sat_all.std()),
        shape_vectors=sv, shape_scale=scale, hue_space=hue_space, sat_space=sat_space, hue_coords=hue_coords, sat_coords=sat_coords,
        t_sdf=config.margin * float(leave_one_out_distances(sv / scale).max()),
        t_hue=config.margin * float(leave_one_out_distances(hue_coords).max()),
        t_satur=config.margin * float(leave_one_out_distances(sat_coords).max()),
        config=config)


_ARRAYS = ("shape_vectors", "shape_scale", "hue_coords", "sat_coords")
_SPACES = ("hue_space", "sat_space")


def save_model(model: RobotModel, stem: str | Path, provenance: dict | None = None) -> tuple[Path, Path]:
    """Write `<stem>.npz` and `<stem>.json`; returns both paths."""
    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    arrays = {name: getattr(model, name) for name in _ARRAYS}
    for name in _SPACES:
        space: Eigenspace = getattr(model, name)
        arrays.update({f"{name}.mean": space.mean, f"{name}.basis": space.basis,
                       f"{name}.eigenvalues": space.eigenvalues})
    npz, js = stem.with_suffix(".npz"), stem.with_suffix(".json")
    np.savez_compressed(npz, **arrays)
    meta = {"version": MODEL_VERSION, "n_images": model.n_images, "k": model.hue_space.k,
            "hue_mean": model.hue_mean, "hue_std": model.hue_std, "sat_mean": model.sat_mean,
            "sat_std": model.sat_std, "t_sdf": model.t_sdf, "t_hue": model.t_hue, "t_satur": model.t_satur,
            "config": asdict(model.config), "provenance": provenance or {}}
    js.write_text(json.dumps(meta, indent=2))
    return npz, js


def load_model(stem: str | Path) -> RobotModel:
    """Read a model written by save_model (stem with or without suffix)."""
    stem = Path(stem)
    if stem.suffix in (".npz", ".json"):
        stem = stem.with_suffix("")
    npz, js = stem.with_suffix(".npz"), stem.with_suffix(".json")
    for p in (npz, js):
        if not p.is_file() or p.stat().st_size == 0:
            raise ModelFileError(f"{p}: model file missing or empty")
    try:
        meta = json.loads(js.read_text())
        with np.load(npz) as data:
            arrays = {k: data[k] for k in data.files}
    except (ValueError, OSError) as exc:
        raise ModelFileError(f"{stem}: unreadable model file ({exc})") from None
    need = list(_ARRAYS) + [f"{s}.{a}" for s in _SPACES for a in ("mean", "basis", "eigenvalues")]
    missing = [k for k in need if k not in arrays] + [k for k in ("version", "hue_mean", "t_sdf") if k not in meta]
    if missing:
        raise ModelFileError(f"{stem}: model file lacks {missing}")
    if meta["version"] != MODEL_VERSION:
        raise ModelFileError(f"{stem}: model version {meta['version']}, expected {MODEL_VERSION}")
    p = arrays["shape_vectors"].shape[0]
    if p < 2 or arrays["hue_coords"].shape[0] != p or arrays["sat_coords"].shape[0] != p:
        raise ModelFileError(f"{stem}: model holds {p} learning images (or inconsistent arrays)")
    spaces = {s: Eigenspace(arrays[f"{s}.mean"], arrays[f"{s}.basis"], arrays[f"{s}.eigenvalues"]) for s in _SPACES}
    return RobotModel(hue_mean=float(meta["hue_mean"]), hue_std=float(meta["hue_std"]),
                      sat_mean=float(meta["sat_mean"]), sat_std=float(meta["sat_std"]),
                      shape_vectors=arrays["shape_vectors"], shape_scale=arrays["shape_scale"], hue_coords=arrays["hue_coords"],
                      sat_coords=arrays["sat_coords"], t_sdf=float(meta["t_sdf"]), t_hue=float(meta["t_hue"]),
                      t_satur=float(meta["t_satur"]), config=LearningConfig(**meta.get("config", {})), **spaces)
