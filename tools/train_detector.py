"""Train the DMLS detector on rendered scenes and export it to ONNX (PyTorch CPU, training only).

    OMP_NUM_THREADS=1 python -m fleetloc.tools.train_detector --scenes 3000 --edge-scenes 3000 \\
        --epochs 36 --val-scenes 600 --val-edge-scenes 300 --max-train-s 1500 --workers 1

Data: `datasets.scenarios.dmls_detector_scenes.make_scene` for seeds TRAIN_SEEDS[0:n], plus
`make_scene(seed, edge_pawn=True)` for seeds EDGE_TRAIN_SEEDS[0:n_edge] (the Pawn straddling the
left/right image border, its box the visible part: the paper's Scenario 1/2 edge poses show only a
sliver of its narrow front or back face), all rendered at 320x240 and shrunk with cv2.INTER_AREA to
the 160x120 model input exactly as `OnnxDetector` does; the ordinary scenes TRAIN_SEEDS[n:n+val]
and the edge scenes EDGE_TRAIN_SEEDS[n_edge:n_edge+val_edge], pooled, pick the score threshold
(best pawn F2); EVAL_SEEDS and the report's scenario scenes are never touched here (`eval_detector`
measures on them). Randomness is seeded (--seed: torch init and the numpy augmentation stream, one
CPU thread), and the step count, not the --max-train-s wall-time budget, ends the schedule when the
machine keeps up. Rendered sets are cached as npz under --cache.

Model (CenterNet-like, anchor-free, ~0.15 M parameters): a plain conv backbone to stride 16 with a
top-down merge back to stride 4 (40x30 cells); per cell a class heatmap (sigmoid, focal loss with
Gaussian-splatted centres, CenterNet's penalty-reduced form) and the distances (l, t, r, b) from the
cell centre to the box edges (softplus x 16 px, GIoU loss weighted by the Gaussian, as in TTFNet).
Export: raw SSD layout — ``boxes [1,1200,4]`` (x_min, y_min, x_max, y_max normalised) and
``scores [1,1200,3]`` = heatmap kept only at its 3x3 local maxima; `OnnxDetector` applies class-wise
NMS. The class names and the input range go into the ONNX metadata and the json beside it.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from fleetloc.datasets.scenarios.dmls_detector_scenes import (CLASS_PREFIXES, EDGE_TRAIN_SEEDS, SCENE_VERSION, TRAIN_SEEDS,
                                                              make_scene)
from fleetloc.factors.dmls.detector import DEFAULT_MODEL
from fleetloc.tools.commands import (check_writable_dir, non_negative_float, non_negative_int, number, positive_float,
                                     positive_int)

LABELS = tuple(CLASS_PREFIXES)
IN_W, IN_H, STRIDE = 160, 120, 4
OUT_W, OUT_H = IN_W // STRIDE, IN_H // STRIDE
REG_SCALE_PX = 16.0
MODEL_NAME = "dmls_detector"


# ------------------------------------------------------------------ data

def _render_one(seed: int, render_wh: tuple[int, int], edge_pawn: bool = False) -> tuple[np.ndarray, list[list[float]]]:
    """One scene shrunk to the model input, and its boxes [class, x0, y0, x1, y1, ignore] at model scale."""
    scene = make_scene(seed, width=render_wh[0], height=render_wh[1], edge_pawn=edge_pawn)
    sx, sy = IN_W / render_wh[0], IN_H / render_wh[1]
    rows = [[LABELS.index(b.label), b.x_min * sx, b.y_min * sy, b.x_max * sx, b.y_max * sy, float(b.ignore)]
            for b in scene.boxes]
    return cv2.resize(scene.image, (IN_W, IN_H), interpolation=cv2.INTER_AREA), rows


def render_set(seeds: range, render_wh: tuple[int, int], cache: Path | None, progress: bool,
               workers: int = 1, edge_pawn: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(N, IN_H, IN_W, 3) uint8 images and (M, 7) boxes [scene, class, x0, y0, x1, y1, ignore] at model scale."""
    kind = "_edge" if edge_pawn else ""
    path = None if cache is None else cache / f"scenes_v{SCENE_VERSION}{kind}_{seeds.start}_{len(seeds)}_{render_wh[0]}x{render_wh[1]}.npz"
    if path is not None and path.is_file():
        data = np.load(path)
        return data["images"], data["boxes"]
    from functools import partial
    from multiprocessing import Pool

    from tqdm import tqdm

    images = np.zeros((len(seeds), IN_H, IN_W, 3), np.uint8)
    rows = []
    work = partial(_render_one, render_wh=render_wh, edge_pawn=edge_pawn)
    with Pool(workers) if workers > 1 else _Serial() as pool:
        done = pool.imap(work, seeds, chunksize=8)
        for i, (img, boxes) in enumerate(tqdm(done, total=len(seeds), desc="render", disable=not progress,
                                               file=sys.stderr, mininterval=2)):
            images[i] = img
            rows += [[i, *r] for r in boxes]
    boxes = np.asarray(rows, np.float32).reshape(-1, 7)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path, images=images, boxes=boxes)
    return images, boxes


class _Serial:
    """Stand-in for a one-process Pool."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def imap(self, fn, items, chunksize=1):
        return map(fn, items)


def augment(rng: np.random.Generator, image: np.ndarray, boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Random zoom-crop (1..1.4), horizontal flip, brightness/contrast and noise; boxes follow (clipped)."""
    img, b = image, boxes.copy()
    zoom = rng.uniform(1.0, 1.4) if rng.random() < 0.5 else 1.0
    if zoom > 1.0:
        cw, ch = IN_W / zoom, IN_H / zoom
        x0, y0 = rng.uniform(0, IN_W - cw), rng.uniform(0, IN_H - ch)
        M = np.array([[zoom, 0, -x0 * zoom], [0, zoom, -y0 * zoom]], np.float32)
        img = cv2.warpAffine(img, M, (IN_W, IN_H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        b[:, [2, 4]] = np.clip((b[:, [2, 4]] - x0) * zoom, 0, IN_W)
        b[:, [3, 5]] = np.clip((b[:, [3, 5]] - y0) * zoom, 0, IN_H)
        b = b[(b[:, 4] - b[:, 2] > 0.5) & (b[:, 5] - b[:, 3] > 0.5)]
        b[:, 6] = np.maximum(b[:, 6], (np.minimum(b[:, 4] - b[:, 2], b[:, 5] - b[:, 3]) < 4.0).astype(np.float32))
    if rng.random() < 0.5:
        img = img[:, ::-1]
        b[:, [2, 4]] = IN_W - b[:, [4, 2]]
    f = img.astype(np.float32) * rng.uniform(0.7, 1.3) + rng.uniform(-20, 20)
    f += rng.normal(0.0, rng.uniform(0.0, 4.0), f.shape)
    return np.clip(f, 0, 255).astype(np.uint8), b


def targets(boxes: np.ndarray) -> tuple[np.ndarray, ...]:
    """Heatmap (C,OUT_H,OUT_W), heat loss weight (C,..), ltrb box per cell (4,..) and its weight (..)."""
    heat = np.zeros((len(LABELS), OUT_H, OUT_W), np.float32)
    hw = np.ones_like(heat)
    reg = np.zeros((4, OUT_H, OUT_W), np.float32)
    rw = np.zeros((OUT_H, OUT_W), np.float32)
    area = np.full((OUT_H, OUT_W), np.inf, np.float32)
    ys, xs = (np.arange(OUT_H) + 0.5) * STRIDE, (np.arange(OUT_W) + 0.5) * STRIDE
    for _, c, x0, y0, x1, y1, ign in boxes:
        c = int(c)
        if ign:  # no demand either way around a barely visible object
            i0, i1 = int(y0 // STRIDE), int(math.ceil(y1 / STRIDE))
            j0, j1 = int(x0 // STRIDE), int(math.ceil(x1 / STRIDE))
            hw[c, i0:i1, j0:j1] = 0.0
            continue
        # the box centre's cell is the one positive; the Gaussian is centred on that cell's centre
        # (so no other cell ties at 1), the (l, t, r, b) regression carries the sub-cell position
        ci = min(int(0.5 * (y0 + y1) // STRIDE), OUT_H - 1)
        cj = min(int(0.5 * (x0 + x1) // STRIDE), OUT_W - 1)
        sxg, syg = max(0.54 * (x1 - x0) / 6, 0.8), max(0.54 * (y1 - y0) / 6, 0.8)
        g = np.exp(-((ys[:, None] - ys[ci]) ** 2) / (2 * syg**2) - ((xs[None, :] - xs[cj]) ** 2) / (2 * sxg**2))
        heat[c] = np.maximum(heat[c], g)
        a = (x1 - x0) * (y1 - y0)
        take = (g > 0.05) & (a < area)
        area[take] = a
        rw[take] = g[take]
        reg[:, take] = np.array([x0, y0, x1, y1], np.float32)[:, None]
    return heat, hw, reg, rw


# ------------------------------------------------------------------ model (torch imported lazily)

def build_net():
    import torch
    from torch import nn
    import torch.nn.functional as F

    def cbr(cin, cout, stride=1):
        return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))

    class Net(nn.Module):
        def __init__(self):
            super().__init__()
            self.s1 = cbr(3, 12, 2)
            self.s2 = nn.Sequential(cbr(12, 24, 2), cbr(24, 24))
            self.s3 = nn.Sequential(cbr(24, 48, 2), cbr(48, 48))
            self.s4 = nn.Sequential(cbr(48, 64, 2), cbr(64, 64))
            self.top, self.lat3, self.lat2 = nn.Conv2d(64, 48, 1), nn.Conv2d(48, 48, 1), nn.Conv2d(24, 48, 1)
            self.fuse3, self.fuse2 = cbr(48, 48), cbr(48, 32)
            self.trunk = cbr(32, 32)
            self.heat, self.reg = nn.Conv2d(32, len(LABELS), 1), nn.Conv2d(32, 4, 1)
            nn.init.constant_(self.heat.bias, -2.19)  # prior 0.1

        def forward(self, x):
            c2 = self.s2(self.s1(x))
            c3 = self.s3(c2)
            c4 = self.s4(c3)
            p3 = self.fuse3(self.lat3(c3) + F.interpolate(self.top(c4), size=c3.shape[-2:], mode="nearest"))
            p2 = self.trunk(self.fuse2(self.lat2(c2) + F.interpolate(p3, size=c2.shape[-2:], mode="nearest")))
            return self.heat(p2), F.softplus(self.reg(p2)) * REG_SCALE_PX

    class Export(nn.Module):
        """float [1,3,H,W] in 0..1 -> boxes [1,N,4] normalised xyxy, scores [1,N,C] at local maxima."""

        def __init__(self, net):
            super().__init__()
            self.net = net
            ys, xs = torch.meshgrid((torch.arange(OUT_H) + 0.5) * STRIDE, (torch.arange(OUT_W) + 0.5) * STRIDE, indexing="ij")
            self.register_buffer("grid", torch.stack([xs, ys, xs, ys]).reshape(1, 4, -1))
            self.register_buffer("sign", torch.tensor([-1.0, -1.0, 1.0, 1.0]).reshape(1, 4, 1))
            self.register_buffer("norm", torch.tensor([IN_W, IN_H, IN_W, IN_H], dtype=torch.float32).reshape(1, 4, 1))

        def forward(self, x):
            logits, ltrb = self.net(x)
            heat = torch.sigmoid(logits)
            peak = heat * (F.max_pool2d(heat, 3, 1, 1) == heat).float()
            boxes = (self.grid + self.sign * ltrb.flatten(2)) / self.norm
            return boxes.permute(0, 2, 1), peak.flatten(2).permute(0, 2, 1)

    return Net, Export


def losses(logits, ltrb, heat, hw, reg, rw):
    """CenterNet focal loss on the heatmap + Gaussian-weighted GIoU loss on the boxes."""
    import torch

    p = torch.sigmoid(logits).clamp(1e-4, 1 - 1e-4)
    pos = (heat >= 1.0).float()
    focal = -(pos * (1 - p) ** 2 * torch.log(p) + (1 - pos) * (1 - heat) ** 4 * p**2 * torch.log(1 - p)) * hw
    n_pos = pos.sum().clamp(min=1.0)
    ys, xs = torch.meshgrid((torch.arange(OUT_H) + 0.5) * STRIDE, (torch.arange(OUT_W) + 0.5) * STRIDE, indexing="ij")
    pred = torch.stack([xs - ltrb[:, 0], ys - ltrb[:, 1], xs + ltrb[:, 2], ys + ltrb[:, 3]], 1)
    iw = (torch.min(pred[:, 2], reg[:, 2]) - torch.max(pred[:, 0], reg[:, 0])).clamp(min=0)
    ih = (torch.min(pred[:, 3], reg[:, 3]) - torch.max(pred[:, 1], reg[:, 1])).clamp(min=0)
    inter = iw * ih
    union = (pred[:, 2] - pred[:, 0]) * (pred[:, 3] - pred[:, 1]) + (reg[:, 2] - reg[:, 0]) * (reg[:, 3] - reg[:, 1]) - inter
    hull = (torch.max(pred[:, 2], reg[:, 2]) - torch.min(pred[:, 0], reg[:, 0])) * \
           (torch.max(pred[:, 3], reg[:, 3]) - torch.min(pred[:, 1], reg[:, 1]))
    giou = inter / union.clamp(min=1e-6) - (hull - union) / hull.clamp(min=1e-6)
    box = ((1 - giou) * rw).sum() / rw.sum().clamp(min=1e-6)
    return focal.sum() / n_pos, box


# ------------------------------------------------------------------ training

def training_seeds(args: argparse.Namespace) -> tuple[range, range]:
    """(ordinary, edge-Pawn) training seeds of `args`; SystemExit if, with edge scenes asked for, the
    ordinary training + validation seeds reach EDGE_TRAIN_SEEDS or the edge ones leave it."""
    seeds = range(TRAIN_SEEDS.start, TRAIN_SEEDS.start + args.scenes)
    edge_seeds = range(EDGE_TRAIN_SEEDS.start, EDGE_TRAIN_SEEDS.start + args.edge_scenes)
    if (args.edge_scenes or args.val_edge_scenes) and (seeds.stop + args.val_scenes > EDGE_TRAIN_SEEDS.start
                                                       or edge_seeds.stop + args.val_edge_scenes > EDGE_TRAIN_SEEDS.stop):
        raise SystemExit(f"--scenes + --val-scenes must stay below EDGE_TRAIN_SEEDS {EDGE_TRAIN_SEEDS}, "
                         f"--edge-scenes inside it")
    return seeds, edge_seeds


def train(args: argparse.Namespace) -> dict:
    seeds, edge_seeds = training_seeds(args)  # before importing torch: a bad command fails without it
    check_writable_dir("--out", args.out)  # and an output that cannot be written before the rendering
    if args.cache:
        check_writable_dir("--cache", args.cache)
    import torch

    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(args.seed)
    cache = Path(args.cache) if args.cache else None
    images, boxes = render_set(seeds, (args.render_width, args.render_height), cache, args.progress, args.workers)
    if args.edge_scenes:
        e_images, e_boxes = render_set(edge_seeds, (args.render_width, args.render_height), cache, args.progress,
                                       args.workers, edge_pawn=True)
        e_boxes[:, 0] += len(images)
        images, boxes = np.concatenate([images, e_images]), np.concatenate([boxes, e_boxes])
    per_scene = [boxes[boxes[:, 0] == i] for i in range(len(images))]
    Net, Export = build_net()
    net = Net()
    opt = torch.optim.AdamW(net.parameters(), lr=args.lr, weight_decay=1e-4)
    steps = args.epochs * math.ceil(len(images) / args.batch)
    from tqdm import tqdm

    t0, history, step, progress = time.time(), [], 0, 0.0
    bar = tqdm(total=steps, desc="train", disable=not args.progress, file=sys.stderr, mininterval=2)
    for epoch in range(args.epochs):
        net.train()
        order, sums, n_seen = rng.permutation(len(images)), np.zeros(2), 0
        for k in range(0, len(order), args.batch):
            # schedule position: steps done, or the wall-time budget used if that is further along
            progress = max(step / steps, (time.time() - t0) / args.max_train_s)
            if progress >= 1.0:
                break
            for group in opt.param_groups:
                group["lr"] = args.lr * lr_factor(progress)
            batch = [augment(rng, images[i], per_scene[i]) for i in order[k:k + args.batch]]
            x = torch.from_numpy(np.stack([b[0] for b in batch])).permute(0, 3, 1, 2).float() / 255.0
            tg = [targets(b[1]) for b in batch]
            heat, hw, reg, rw = (torch.from_numpy(np.stack([t[j] for t in tg])) for j in range(4))
            logits, ltrb = net(x)
            l_heat, l_box = losses(logits, ltrb, heat, hw, reg, rw)
            loss = l_heat + args.box_weight * l_box
            opt.zero_grad()
            loss.backward()
            opt.step()
            step += 1
            sums += [l_heat.item() * len(batch), l_box.item() * len(batch)]
            n_seen += len(batch)
            bar.update(1)
        history.append({"epoch": epoch + 1, "heat_loss": sums[0] / max(n_seen, 1), "box_loss": sums[1] / max(n_seen, 1),
                        "elapsed_s": round(time.time() - t0, 1)})
        bar.set_postfix(heat=f"{history[-1]['heat_loss']:.3f}", box=f"{history[-1]['box_loss']:.3f}")
        if progress >= 1.0:
            break
    bar.close()
    train_s = time.time() - t0
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    onnx_path = out / f"{MODEL_NAME}.onnx"
    export(Export(net.eval()).eval(), onnx_path)
    meta = {"model": onnx_path.name, "labels": list(LABELS), "layout": "ssd", "input_size": [IN_W, IN_H],
            "input_layout": "NCHW", "input_range": [0.0, 1.0], "architecture": "CenterNet-like conv net, stride 4, "
            f"{sum(p.numel() for p in net.parameters())} parameters",
            "training": {"seeds": [seeds.start, seeds.stop], "edge_pawn_seeds": [edge_seeds.start, edge_seeds.stop],
                         "scene_version": SCENE_VERSION, "render_size": [args.render_width, args.render_height],
                         "epochs": args.epochs, "batch": args.batch, "lr": args.lr, "torch_seed": args.seed,
                         "threads": args.threads, "train_s": round(train_s, 1), "steps": step,
                         "planned_steps": steps, "max_train_s": args.max_train_s, "history": history}}
    val = range(seeds.stop, seeds.stop + args.val_scenes)
    val_edge = range(edge_seeds.stop, edge_seeds.stop + args.val_edge_scenes)
    meta["score_threshold"], meta["validation"] = choose_threshold(onnx_path, val, args, val_edge)
    meta["validation"]["seeds"] = [val.start, val.stop]
    meta["validation"]["edge_pawn_seeds"] = [val_edge.start, val_edge.stop]
    onnx_path.with_suffix(".json").write_text(json.dumps(meta, indent=2) + "\n")
    return meta


def lr_factor(progress: float, warmup: float = 0.05, floor: float = 0.02) -> float:
    """Learning-rate multiplier at schedule position 0..1: linear warm-up, then cosine down to `floor`."""
    if progress < warmup:
        return floor + (1.0 - floor) * progress / warmup
    return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * (progress - warmup) / (1.0 - warmup)))


def export(model, path: Path) -> None:
    """Legacy TorchScript ONNX export (opset 17), then class names + input range as metadata."""
    import onnx
    import torch

    x = torch.zeros(1, 3, IN_H, IN_W)
    torch.onnx.export(model, (x,), str(path), dynamo=False, opset_version=17, input_names=["images"],
                      output_names=["boxes", "scores"])
    m = onnx.load(str(path))
    for key, value in (("labels", json.dumps(list(LABELS))), ("input_range", "[0.0, 1.0]")):
        m.metadata_props.append(onnx.StringStringEntryProto(key=key, value=value))
    onnx.save(m, str(path))


def validate(onnx_path: Path, blocks: list[tuple[range, bool]], thresholds: list[float],
             render_wh: tuple[int, int], iou_min: float = 0.5) -> dict[float, dict[str, dict]]:
    """{threshold: {label: ClassTally.summary(), "all": pooled}} over the scenes of every (seeds,
    edge_pawn) block pooled: `tools.eval_detector.evaluate_blocks` (IoU >= iou_min, VOC style)."""
    from fleetloc.tools.eval_detector import evaluate_blocks

    return evaluate_blocks(onnx_path, blocks, thresholds=thresholds, iou_min=iou_min, render_wh=render_wh)


def choose_threshold(onnx_path: Path, seeds: range, args: argparse.Namespace,
                     edge_seeds: range = range(0)) -> tuple[float, dict]:
    """Score threshold with the best pawn F-beta (ties: the lower) on validation scenes (training range):
    ordinary scenes `seeds` and edge-Pawn scenes `edge_seeds` pooled, as the training set mixes both
    (the DMLS must find the Pawn at the image edges too, so the operating point is chosen there as well).

    beta = args.f_beta (default 2: recall weighs twice precision, since for the DMLS a missed Pawn
    loses the pose while a false box is refused downstream by the costmap cluster and handshake).
    """
    thresholds = [round(t, 2) for t in np.arange(0.2, 0.81, 0.05)]
    res = validate(onnx_path, [(seeds, False), (edge_seeds, True)], thresholds, (args.render_width, args.render_height))
    b2 = args.f_beta ** 2

    def f_beta(t):
        pawn = res[t]["pawn"]
        r, p = pawn["recall"] or 0.0, pawn["precision"] or 0.0
        return (1 + b2) * r * p / (b2 * p + r) if r + p else 0.0
    best = max(thresholds, key=lambda t: (round(f_beta(t), 4), -t))
    return best, {"rule": f"max pawn F{args.f_beta:g}", "pawn_f_beta": f_beta(best), "per_class": res[best],
                  "pawn_curve": {str(t): {k: res[t]["pawn"][k] for k in ("recall", "precision")} for t in thresholds}}


def register(subparsers) -> None:
    p = subparsers.add_parser("train-detector", help="train the DMLS detector on rendered scenes, export ONNX",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenes", type=positive_int, default=3000,
                   help="ordinary training scenes, seeds from TRAIN_SEEDS (default 3000)")
    p.add_argument("--edge-scenes", type=non_negative_int, default=1500,
                   help="extra training scenes with the Pawn straddling an image border, seeds from EDGE_TRAIN_SEEDS "
                        "(default 1500; 0: none)")
    p.add_argument("--val-scenes", type=positive_int, default=600,
                   help="ordinary scenes after the training ones that pick the score threshold (default 600)")
    p.add_argument("--val-edge-scenes", type=non_negative_int, default=300,
                   help="edge-Pawn scenes after the training ones (EDGE_TRAIN_SEEDS) pooled into the threshold choice "
                        "(default 300; 0: none)")
    p.add_argument("--epochs", type=positive_int, default=8, help="passes over the training scenes (default 8)")
    p.add_argument("--max-train-s", type=positive_float, default=1500.0,
                   help="wall-time budget in seconds: the schedule follows whichever of steps/time is further along "
                        "(default 1500)")
    p.add_argument("--batch", type=positive_int, default=32, help="scenes per optimiser step (default 32)")
    p.add_argument("--lr", type=positive_float, default=3e-3,
                   help="peak AdamW learning rate: a linear warm-up to it, then a cosine decay (default 0.003)")
    p.add_argument("--box-weight", type=non_negative_float, default=2.0,
                   help="weight of the GIoU box loss beside the heatmap loss (default 2)")
    p.add_argument("--render-width", type=number(int, ge=IN_W), default=320,
                   help=f"width the scenes are rendered at before the shrink to the {IN_W}x{IN_H} model input, "
                        f"at least {IN_W} (default 320)")
    p.add_argument("--render-height", type=number(int, ge=IN_H), default=240,
                   help=f"height the scenes are rendered at, at least {IN_H} (default 240)")
    p.add_argument("--seed", type=non_negative_int, default=0, help="torch init / augmentation seed (default 0)")
    p.add_argument("--workers", type=positive_int, default=1, help="processes rendering the training scenes (default 1)")
    p.add_argument("--f-beta", type=positive_float, default=2.0,
                   help="the score threshold maximises the pawn's F-beta on the validation scenes (default 2: recall "
                        "weighs twice precision)")
    p.add_argument("--threads", type=positive_int, default=1,
                   help="torch CPU threads (default 1: on a shared 2-core machine 2 threads were 5x slower)")
    p.add_argument("--out", default=str(DEFAULT_MODEL.parent), metavar="DIR",
                   help=f"folder for {MODEL_NAME}.onnx and its .json (default: factors/dmls/models in the package, "
                        "the shipped model the DMLS detector loads)")
    p.add_argument("--cache", default="out/detector_cache", metavar="DIR",
                   help="npz cache of the rendered sets (default out/detector_cache; '': none)")
    p.add_argument("--no-progress", dest="progress", action="store_false",
                   help="no progress bars (default: shown on stderr)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    meta = train(args)
    print(json.dumps({k: meta[k] for k in ("model", "score_threshold", "validation")}, indent=2))
    return 0


def main(argv: list[str] | None = None) -> int:
    from fleetloc.tools.commands import standalone

    return standalone(register, "python -m fleetloc.tools.train_detector",
                      ["train-detector", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    sys.exit(main())
