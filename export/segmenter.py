"""The water segmenter: a tiny encoder-decoder that turns a 128x128 RGB frame into a water
probability map, trained on RiverFollow renders (or a folder of real image/mask pairs) and
exported to ``segmenter.onnx`` for the runtime.

Read top to bottom: :class:`SegmenterArgs` (every option), the network (:class:`TinyUNet`),
the data (:func:`render_dataset`, :func:`load_folder`), the appearance augmentation
(:func:`augment`), training (:func:`train`), evaluation (:func:`evaluate`) and export
(:func:`export_onnx`).

Contract (``cade.runtime.signatures.MODEL_SIGNATURES["segmenter"]``): input ``rgb[B,3,128,128]``
float32 in [0, 1] (the runtime resizes camera frames with OpenCV ``INTER_AREA``, no
mean/std: the network normalises internally), output ``water_prob[B,1,128,128]`` in [0, 1];
a pixel is water when its probability is > 0.5 (``cade.contract.water_mask``).

Speed: the network decodes only down to 32x32 (plus a 64x64 skip logit) and upsamples the
logit map bilinearly; the observation is 16x16 patches, so finer decoding buys nothing the
policy sees. With the default width (8) it runs in about 0.8 ms per frame in onnxruntime on
one thread of this project's 2-core CPU.
"""

from __future__ import annotations

import json
import math
import time
import warnings
import zlib
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from cade.contract import MASK_SIZE, PATCH_GRID, Pose, patchify
from cade.progress import progress
from cade.sim.river.camera import Camera
from cade.sim.river.world import RiverWorld

DIFFICULTIES = ("easy", "medium", "hard")
TRAIN_SEED_BASE = 100_000
"""Render seeds for training are ``TRAIN_SEED_BASE + i``."""
HELDOUT_SEED_BASE = 200_000
"""Held-out render seeds (never trained on) are ``HELDOUT_SEED_BASE + i``."""
RENDER_SIZE = (192, 128)
"""(width, height) of the RGB render before the runtime's INTER_AREA resize to 128x128: the
3:2 aspect of the 720x480 videos the runtime sees, so training sees the same squash."""
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff")


@dataclass
class SegmenterArgs:
    """Options of ``cade-export segmenter``."""

    out: str = "runs/segmenter"
    """Output directory: ``segmenter.pt`` (checkpoint), ``segmenter.onnx``, ``metrics.json``,
    ``preview.png``."""
    data: str | None = None
    """Folder of real image/mask pairs (``images/*.jpg`` + ``masks/*.png``, same stems; mask
    pixel > 127 (or > 0 for 0/1 masks) is water). When given, the segmenter trains on it
    instead of renders; a deterministic 15 % of the pairs is held out for the IoU."""
    train_seeds: int = 48
    """Number of river worlds (seeds) rendered for training (difficulties cycle)."""
    heldout_seeds: int = 12
    """Number of held-out river worlds (other seeds) rendered for the reported IoU."""
    frames_per_seed: int = 40
    """Frames rendered per training world (held-out worlds render half as many)."""
    off_river_fraction: float = 0.35
    """Fraction of frames from off-river or bank-facing poses (little or no water in view)."""
    jpeg_fraction: float = 0.5
    """Fraction of rendered frames passed through JPEG compression (video-like artefacts)."""
    epochs: int = 6
    """Passes over the training set."""
    batch_size: int = 32
    """Images per optimiser step."""
    lr: float = 3e-3
    """Peak Adam learning rate (cosine decay to 5 % of it)."""
    width: int = 8
    """Channels of the first encoder stage (later stages use 2x and 4x)."""
    seed: int = 0
    """Seed of the network initialisation, augmentation and pose sampling."""
    threads: int = 1
    """torch CPU threads for training (1: on a shared 2-core machine more threads only
    contend)."""


# --- network ---------------------------------------------------------------------------------


def _conv_bn_relu(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True)
    )


class TinyUNet(nn.Module):
    """Encoder 128 -> 64 -> 32 -> 16 pixels (``w``, ``2w``, ``4w`` channels), one decoder stage
    back to 32 with a skip, a 64x64 skip logit, bilinear upsampling of the logits to 128."""

    def __init__(self, width: int = 8) -> None:
        super().__init__()
        if width < 1:
            raise ValueError(f"width must be >= 1, got {width}")
        self.width = width
        w = width
        self.enc1 = _conv_bn_relu(3, w, 2)
        self.enc2 = nn.Sequential(_conv_bn_relu(w, 2 * w, 2), _conv_bn_relu(2 * w, 2 * w))
        self.enc3 = nn.Sequential(_conv_bn_relu(2 * w, 4 * w, 2), _conv_bn_relu(4 * w, 4 * w))
        self.dec2 = _conv_bn_relu(4 * w + 2 * w, 2 * w)
        self.head32 = nn.Conv2d(2 * w, 1, 1)
        self.head64 = nn.Conv2d(w, 1, 1)

    def logits(self, rgb: torch.Tensor) -> torch.Tensor:
        """``rgb[B,3,128,128]`` in [0, 1] -> water logits ``[B,1,128,128]``."""
        x = rgb * 2.0 - 1.0
        a = self.enc1(x)
        b = self.enc2(a)
        c = self.enc3(b)
        up = F.interpolate(c, scale_factor=2.0, mode="bilinear", align_corners=False)
        d = self.dec2(torch.cat([up, b], dim=1))
        z = F.interpolate(self.head32(d), scale_factor=2.0, mode="bilinear", align_corners=False)
        z = z + self.head64(a)
        return F.interpolate(z, scale_factor=2.0, mode="bilinear", align_corners=False)

    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        """``rgb[B,3,128,128]`` in [0, 1] -> water probability ``[B,1,128,128]``."""
        return torch.sigmoid(self.logits(rgb))


# --- data ------------------------------------------------------------------------------------


def to_model_input(frame_rgb: np.ndarray) -> np.ndarray:
    """An RGB uint8 frame of any size -> ``[3,128,128]`` float32 in [0, 1], resized with
    ``INTER_AREA`` exactly as the runtime does (manifest ``segmenter.resize = "area"``)."""
    small = cv2.resize(frame_rgb, (MASK_SIZE, MASK_SIZE), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(small.transpose(2, 0, 1), dtype=np.float32) / 255.0


def _jpeg(rgb: np.ndarray, quality: int) -> np.ndarray:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("OpenCV could not JPEG-encode a render")
    return cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def _off_river_pose(world: RiverWorld, rng: np.random.Generator) -> Pose:
    """A pose off the river or facing a bank: a safe pose shifted sideways, turned, raised."""
    p = world.random_safe_pose(rng)
    turn = rng.uniform(45.0, 180.0) * rng.choice([-1.0, 1.0])
    side = rng.uniform(-40.0, 40.0)
    psi = math.radians(p.yaw_deg)
    return Pose(
        north=p.north - side * math.sin(psi),
        east=p.east + side * math.cos(psi),
        altitude=float(rng.uniform(1.0, 14.0)),
        yaw_deg=((p.yaw_deg + turn + 180.0) % 360.0) - 180.0,
    )


def render_dataset(
    seeds: list[int], frames_per_seed: int, off_river_fraction: float, jpeg_fraction: float,
    rng: np.random.Generator, desc: str = "render",
) -> tuple[np.ndarray, np.ndarray]:
    """RiverFollow renders of the given world seeds (difficulty cycles easy/medium/hard).

    Returns ``rgb[N,3,128,128]`` float32 in [0, 1] (rendered at :data:`RENDER_SIZE`, some
    JPEG-compressed, then INTER_AREA-resized like the runtime) and ``mask[N,1,128,128]``
    float32 in {0, 1} from ``Camera.render_mask``.
    """
    cam = Camera()
    rgbs, masks = [], []
    for i, seed in enumerate(progress(seeds, desc=desc, unit="world")):
        world = RiverWorld.generate(seed=seed, difficulty=DIFFICULTIES[i % len(DIFFICULTIES)])
        for _ in range(frames_per_seed):
            if rng.random() < off_river_fraction:
                pose = _off_river_pose(world, rng)
            else:
                pose = world.random_safe_pose(rng)
            rgb = cam.render_rgb(world, pose, RENDER_SIZE[0], RENDER_SIZE[1], rng)
            if rng.random() < jpeg_fraction:
                rgb = _jpeg(rgb, int(rng.integers(25, 90)))
            rgbs.append(to_model_input(rgb))
            masks.append(cam.render_mask(world, pose, size=MASK_SIZE)[None].astype(np.float32))
    return np.stack(rgbs), np.stack(masks)


def load_folder(directory: str | Path) -> tuple[list[str], np.ndarray, np.ndarray]:
    """Image/mask pairs from ``DIR/images/<stem>.<jpg|png|...>`` and ``DIR/masks/<stem>.png``.

    Returns the stems, ``rgb[N,3,128,128]`` and ``mask[N,1,128,128]`` (as
    :func:`render_dataset`); masks are resized with nearest-neighbour. Raises ``ValueError``
    for a missing folder, no pairs, or an unreadable file.
    """
    root = Path(directory)
    img_dir, mask_dir = root / "images", root / "masks"
    for d in (img_dir, mask_dir):
        if not d.is_dir():
            raise ValueError(f"{root}: expected sub-folder {d.name}/ (layout: images/*.jpg, "
                             "masks/*.png with the same file stems)")
    masks_by_stem = {p.stem: p for p in mask_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES}
    pairs = sorted((p.stem, p, masks_by_stem[p.stem]) for p in img_dir.iterdir()
                   if p.suffix.lower() in IMAGE_SUFFIXES and p.stem in masks_by_stem)
    if not pairs:
        raise ValueError(f"{root}: no image/mask pairs with matching stems in images/ and masks/")
    stems, rgbs, masks = [], [], []
    for stem, ip, mp in progress(pairs, desc="load", unit="img"):
        bgr = cv2.imread(str(ip), cv2.IMREAD_COLOR)
        m = cv2.imread(str(mp), cv2.IMREAD_GRAYSCALE)
        if bgr is None or m is None:
            raise ValueError(f"{root}: cannot read {ip.name if bgr is None else mp.name}")
        water = m > (127 if m.max() > 1 else 0)
        m_small = cv2.resize(water.astype(np.uint8), (MASK_SIZE, MASK_SIZE),
                             interpolation=cv2.INTER_NEAREST)
        stems.append(stem)
        rgbs.append(to_model_input(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)))
        masks.append(m_small[None].astype(np.float32))
    return stems, np.stack(rgbs), np.stack(masks)


def heldout_split(stems: list[str], fraction: float = 0.15) -> np.ndarray:
    """Deterministic held-out selection by a stable hash of each stem (``True`` = held out)."""
    return np.array([zlib.crc32(s.encode()) % 1000 < fraction * 1000 for s in stems])


# --- augmentation ----------------------------------------------------------------------------


def _blur(x: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    """Per-image separable Gaussian blur (``sigma[B]`` pixels; 0 = unchanged)."""
    r = 3
    t = torch.arange(-r, r + 1, dtype=x.dtype)
    k = torch.exp(-(t[None] ** 2) / (2 * sigma.clamp(min=1e-3)[:, None] ** 2))
    k = k / k.sum(dim=1, keepdim=True)  # [B, 7]
    b, c, h, w = x.shape
    y = x.reshape(1, b * c, h, w)
    kc = k.repeat_interleave(c, dim=0)
    y = F.conv2d(F.pad(y, (r, r, 0, 0), mode="reflect"), kc[:, None, None, :], groups=b * c)
    y = F.conv2d(F.pad(y, (0, 0, r, r), mode="reflect"), kc[:, None, :, None], groups=b * c)
    return y.reshape(b, c, h, w)


def augment(rgb: torch.Tensor, mask: torch.Tensor, g: torch.Generator
            ) -> tuple[torch.Tensor, torch.Tensor]:
    """Strong appearance augmentation (geometry only flips): horizontal flip, brightness,
    contrast, saturation, per-channel gain (colour cast), gamma, shadows (a darkened
    half-plane), specular glare blobs, blur and sensor noise. ``rgb`` in [0, 1]."""
    b, _, h, w = rgb.shape

    def u(lo: float, hi: float, *shape: int) -> torch.Tensor:
        return lo + (hi - lo) * torch.rand(*(shape or (b,)), generator=g)

    def coin(p: float) -> torch.Tensor:
        return torch.rand(b, generator=g) < p

    flip = coin(0.5)
    rgb = torch.where(flip[:, None, None, None], rgb.flip(-1), rgb)
    mask = torch.where(flip[:, None, None, None], mask.flip(-1), mask)
    x = rgb * u(0.55, 1.45)[:, None, None, None]  # brightness
    mean = x.mean(dim=(1, 2, 3), keepdim=True)
    x = (x - mean) * u(0.5, 1.5)[:, None, None, None] + mean  # contrast
    grey = x.mean(dim=1, keepdim=True)
    x = (x - grey) * u(0.3, 1.6)[:, None, None, None] + grey  # saturation
    x = x * u(0.8, 1.2, b, 3)[:, :, None, None]  # colour cast
    x = x.clamp(0.0, 1.0) ** u(0.6, 1.6)[:, None, None, None]  # gamma
    # shadow: a random half-plane darkened by 30-65 %
    yy, xx = torch.meshgrid(torch.linspace(-1, 1, h), torch.linspace(-1, 1, w), indexing="ij")
    ang = u(0.0, 2 * math.pi)
    side = (xx[None] * torch.cos(ang)[:, None, None] + yy[None] * torch.sin(ang)[:, None, None]
            > u(-0.6, 0.6)[:, None, None])
    shade = torch.where(side & coin(0.35)[:, None, None], u(0.35, 0.7)[:, None, None], 1.0)
    x = x * shade[:, None]
    # glare: up to 4 bright Gaussian blobs (sun glints / specular reflections)
    glare = torch.zeros(b, 1, h, w)
    for _ in range(4):
        cx, cy = u(-1, 1)[:, None, None], u(-1, 1)[:, None, None]
        s = u(0.02, 0.25)[:, None, None]
        amp = u(0.3, 1.0)[:, None, None] * coin(0.3)[:, None, None]
        glare = glare + (amp * torch.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * s**2)))[:, None]
    x = x + glare
    x = torch.where(coin(0.4)[:, None, None, None], _blur(x, u(0.3, 1.5)), x)
    x = x + torch.randn(x.shape, generator=g) * u(0.0, 0.06)[:, None, None, None]
    return x.clamp(0.0, 1.0), mask


# --- training and evaluation -----------------------------------------------------------------


def soft_dice_loss(prob: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    inter = (prob * target).sum(dim=(1, 2, 3))
    total = prob.sum(dim=(1, 2, 3)) + target.sum(dim=(1, 2, 3))
    return (1.0 - (2 * inter + 1.0) / (total + 1.0)).mean()


@torch.no_grad()
def evaluate(model: TinyUNet, rgb: np.ndarray, mask: np.ndarray, batch: int = 64
             ) -> dict[str, float]:
    """Water IoU (pixels, pooled over the set), pixel accuracy, and the fraction of the 16x16
    observation cells that equal those of the true mask (what the policy sees)."""
    model.eval()
    inter = union = correct = cells_equal = 0
    for i in range(0, len(rgb), batch):
        pred = model(torch.from_numpy(rgb[i:i + batch])).numpy() > 0.5
        true = mask[i:i + batch] > 0.5
        inter += int(np.sum(pred & true))
        union += int(np.sum(pred | true))
        correct += int(np.sum(pred == true))
        cells_equal += int(np.sum(patchify(pred[:, 0]) == patchify(true[:, 0])))
    n = len(rgb)
    return {
        "iou": inter / union if union else 1.0,
        "pixel_accuracy": correct / (n * MASK_SIZE * MASK_SIZE),
        "obs_cell_accuracy": cells_equal / (n * PATCH_GRID * PATCH_GRID),
        "images": n,
    }


def _cached_renders(args: SegmenterArgs, rng: np.random.Generator
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Training and held-out renders, cached in ``OUT/renders-<key>.npz`` (uint8) so that
    re-training with other training options does not render again."""
    key_fields = ("train_seeds", "heldout_seeds", "frames_per_seed", "off_river_fraction",
                  "jpeg_fraction", "seed")
    key = zlib.crc32(json.dumps([getattr(args, k) for k in key_fields]).encode())
    cache = Path(args.out) / f"renders-{key:08x}.npz"
    if cache.is_file():
        with np.load(cache) as z:
            return tuple(z[k].astype(np.float32) / (255.0 if k.endswith("rgb") else 1.0)
                         for k in ("tr_rgb", "tr_mask", "va_rgb", "va_mask"))
    tr_rgb, tr_mask = render_dataset(
        [TRAIN_SEED_BASE + i for i in range(args.train_seeds)], args.frames_per_seed,
        args.off_river_fraction, args.jpeg_fraction, rng, desc="render train")
    va_rgb, va_mask = render_dataset(
        [HELDOUT_SEED_BASE + i for i in range(args.heldout_seeds)],
        max(1, args.frames_per_seed // 2), args.off_river_fraction, args.jpeg_fraction, rng,
        desc="render held-out")
    cache.parent.mkdir(parents=True, exist_ok=True)
    np.savez(cache, tr_rgb=np.round(tr_rgb * 255).astype(np.uint8),
             tr_mask=tr_mask.astype(np.uint8), va_rgb=np.round(va_rgb * 255).astype(np.uint8),
             va_mask=va_mask.astype(np.uint8))
    return tr_rgb, tr_mask, va_rgb, va_mask


def train(args: SegmenterArgs) -> tuple[TinyUNet, dict, tuple[np.ndarray, np.ndarray]]:
    """Build the data set, train, evaluate on held-out data.

    Returns the model (eval mode), the metrics and the held-out ``(rgb, mask)`` arrays."""
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(args.seed)
    t0 = time.perf_counter()
    if args.data:
        stems, rgb, mask = load_folder(args.data)
        held = heldout_split(stems)
        if held.all() or not held.any():
            raise ValueError(f"{args.data}: need enough pairs for a train/held-out split "
                             f"(got {len(stems)})")
        tr_rgb, tr_mask, va_rgb, va_mask = rgb[~held], mask[~held], rgb[held], mask[held]
        source = f"folder {Path(args.data).name} ({len(stems)} pairs)"
    else:
        tr_rgb, tr_mask, va_rgb, va_mask = _cached_renders(args, rng)
        source = (f"RiverFollow renders, {args.train_seeds} train worlds x "
                  f"{args.frames_per_seed} frames, seeds {TRAIN_SEED_BASE}+")
    t_data = time.perf_counter() - t0

    model = TinyUNet(args.width)
    opt = torch.optim.Adam(model.parameters(), lr=args.lr)
    steps_per_epoch = math.ceil(len(tr_rgb) / args.batch_size)
    sched = torch.optim.lr_scheduler.OneCycleLR(
        opt, max_lr=args.lr, total_steps=args.epochs * steps_per_epoch, pct_start=0.15,
        final_div_factor=20.0)
    g = torch.Generator().manual_seed(args.seed)
    tr_rgb_t, tr_mask_t = torch.from_numpy(tr_rgb), torch.from_numpy(tr_mask)
    bar = progress(range(args.epochs * steps_per_epoch), desc="train", unit="step")
    losses: list[float] = []
    for epoch in range(args.epochs):
        model.train()
        perm = torch.randperm(len(tr_rgb), generator=g)
        for i in range(steps_per_epoch):
            idx = perm[i * args.batch_size:(i + 1) * args.batch_size]
            x, y = augment(tr_rgb_t[idx], tr_mask_t[idx], g)
            logits = model.logits(x)
            loss = F.binary_cross_entropy_with_logits(logits, y) + soft_dice_loss(
                torch.sigmoid(logits), y)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            losses.append(float(loss))
            bar.update()
            bar.set_postfix(epoch=epoch, loss=f"{np.mean(losses[-20:]):.3f}")
    bar.close()
    heldout = evaluate(model, va_rgb, va_mask)
    aug_rgb, aug_mask = augment(torch.from_numpy(va_rgb), torch.from_numpy(va_mask),
                                torch.Generator().manual_seed(12345))
    heldout_aug = evaluate(model, aug_rgb.numpy(), aug_mask.numpy())
    metrics = {
        "source": source,
        "heldout": heldout,
        "heldout_augmented": heldout_aug,
        "train_images": len(tr_rgb),
        "final_loss": float(np.mean(losses[-20:])),
        "data_seconds": round(t_data, 1),
        "train_seconds": round(time.perf_counter() - t0 - t_data, 1),
        "parameters": sum(p.numel() for p in model.parameters()),
        "args": asdict(args),
    }
    model.eval()
    return model, metrics, (va_rgb, va_mask)


# --- checkpoint and export -------------------------------------------------------------------


def save_checkpoint(model: TinyUNet, metrics: dict, path: str | Path) -> None:
    torch.save({"width": model.width, "state_dict": model.state_dict(), "metrics": metrics},
               path)


def load_checkpoint(path: str | Path) -> tuple[TinyUNet, dict]:
    """``segmenter.pt`` -> (model in eval mode, metrics); ``ValueError`` if it is not one."""
    try:
        ck = torch.load(path, map_location="cpu", weights_only=False)
    except (OSError, RuntimeError) as e:
        raise ValueError(f"{path}: cannot read segmenter checkpoint: {e}") from None
    if not isinstance(ck, dict) or "state_dict" not in ck or "width" not in ck:
        raise ValueError(f"{path}: not a segmenter checkpoint (written by cade-export segmenter)")
    model = TinyUNet(int(ck["width"]))
    model.load_state_dict(ck["state_dict"])
    return model.eval(), dict(ck.get("metrics", {}))


def export_onnx(model: TinyUNet, path: str | Path) -> None:
    """Export ``rgb[B,3,128,128] -> water_prob[B,1,128,128]`` with a dynamic batch.

    Uses the TorchScript exporter (``dynamo=False``): it folds BatchNorm into the
    convolutions and exports in about a second, against ~9 s for the dynamo exporter.
    """
    model = model.eval()
    dummy = torch.rand(1, 3, MASK_SIZE, MASK_SIZE)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(
            model, (dummy,), str(path), input_names=["rgb"], output_names=["water_prob"],
            dynamic_axes={"rgb": {0: "B"}, "water_prob": {0: "B"}}, opset_version=17,
            dynamo=False,
        )


def save_preview(model: TinyUNet, rgb: np.ndarray, mask: np.ndarray, path: str | Path,
                 n: int = 8) -> None:
    """A PNG grid: held-out frames (top), true mask (middle), predicted mask (bottom)."""
    with torch.no_grad():
        pred = model(torch.from_numpy(rgb[:n])).numpy()
    def row(imgs: np.ndarray) -> np.ndarray:
        return np.concatenate(list(imgs), axis=1)
    top = row((rgb[:n].transpose(0, 2, 3, 1) * 255).astype(np.uint8))
    mid = row(np.repeat((mask[:n, 0, :, :, None] * 255).astype(np.uint8), 3, axis=-1))
    bot = row(np.repeat((pred[:, 0, :, :, None] * 255).astype(np.uint8), 3, axis=-1))
    cv2.imwrite(str(path), cv2.cvtColor(np.concatenate([top, mid, bot], axis=0),
                                        cv2.COLOR_RGB2BGR))


def run(args: SegmenterArgs) -> dict:
    """``cade-export segmenter``: train, then write checkpoint, ONNX, metrics and preview."""
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    model, metrics, (va_rgb, va_mask) = train(args)
    save_checkpoint(model, metrics, out / "segmenter.pt")
    export_onnx(model, out / "segmenter.onnx")
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    save_preview(model, va_rgb, va_mask, out / "preview.png")
    return metrics
