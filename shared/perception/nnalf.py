"""NNaLF (section III.C): a UNet++ segmenter with a ResNet18 encoder, then a weighted line fit.

The network segments the target contour's contact region in the raw RGB tactile image; the
region's weighted principal axis (:func:`~shared.perception.lines.fit_line_grid`) is the
contour line, which :func:`~shared.perception.lines.line_to_features` turns into the
tactile points s1, s2 and the contour features xi like the classical extractors' lines.

Pieces (all plain torch, no torchvision; tensors and arrays in and out):

- :class:`ResNet18Encoder`: He et al. 2016's ResNet18 (BasicBlock, layers [2, 2, 2, 2], a 7 x 7
  stride-2 stem and a max pool), its channels scaled by ``width`` (rounded to multiples of 8). It
  gives five feature maps at 1/2 ... 1/32 of the input.
- :class:`UNetPlusPlus`: Zhou et al. 2018's nested decoder. Node X^{i,j} (level i = 1/2^(i+1) of
  the input, column j >= 1) is two 3 x 3 conv-BN-ReLU over the concatenation of all the earlier
  nodes of its level X^{i,0..j-1} (X^{i,0} = the encoder's map) and the upsampled X^{i+1,j-1}. The
  last node X^{0,4} (1/2 resolution) is upsampled to the input size and a light conv block and a
  1 x 1 head give one logit per input pixel. ``deep_supervision`` adds 1 x 1 heads on
  X^{0,1..3} (upsampled likewise) that training can add to its loss; inference uses the last.
- :class:`PerImageNormalise` (the network's first, fixed stage): the log of each colour channel
  minus its own Gaussian low-pass (sigma :data:`HIGHPASS_SIGMA_FULLRES_PX` px of the full-size
  image). The sensor's image is the background times the gel's shading (the renderer's model and
  the Mini's optics), so this log ratio cancels any smooth background, vignetting, exposure and
  per-channel gain: what is left is the shading of the gel's deformation, which is what a real
  sensor with a different background and the renderer have in common.

The image is first resized (``cv2.INTER_AREA``) from the sensor's 320 x 240 to the configured
``input_size``; the probabilities are fitted at that size and the line is mapped back to the
sensor's pixels.

Line fit (the choices the paper leaves open, see :func:`line_from_probability`): the pixels whose
probability exceeds ``threshold``; of their 8-connected regions, the one nearest the image
centre among the substantial ones (the dataset's target rule, and a follower's: it keeps its
contour centred; the network is trained to segment only the target, this guards the cases where
it also marks a distractor, and drops stray blobs); its pixels weighted by probability over the
local half-width of the region (so the line follows the contour's length, as the labelled crest
does, not the region's area). Fewer than ``min_area_px`` (sensor pixels) above the threshold:
no contact (None).

Weights: :func:`load_segmenter` reads an inference checkpoint written by :func:`save_segmenter`
(the config, the state dict in fp16 to keep the file small, loaded as fp32, and the validation
numbers). :data:`DEFAULT_WEIGHTS` is the checkpoint shipped with the repo
(``shared/perception/weights``, see its README for how it was trained and what each inference
choice costs); :mod:`shared.perception.nnalf_extractor` runs them. Threads: torch's intra-op
threads are process-wide and are left alone unless ``make_nnalf_extractor`` is given
``threads``; on a machine whose other cores are busy, use one (a descheduled second OpenMP
thread stalls every operator). Device: the CPU by default; ``device="cuda"`` (or ``"auto"``: CUDA
when torch sees a GPU) runs the network on the GPU, the line fit stays on the CPU.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, ClassVar, Literal

import cv2
import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812 (the usual name)
from torch import nn

from shared.perception.lines import ContourLine, fit_line_grid

SENSOR_SIZE = (320, 240)  # (width, height) of the sensor's image [px]
HIGHPASS_SIGMA_FULLRES_PX = 25.0  # [px of the 320 x 240 image] the background estimate's scale
CHECKPOINT_FORMAT = "vbt-nnalf-segmenter"
CHECKPOINT_VERSION = 1
WEIGHTS_DIR = Path(__file__).parent / "weights"
DEFAULT_WEIGHTS = WEIGHTS_DIR / "nnalf.pt"
# The checkpoints that ship in WEIGHTS_DIR, by the name a config or command may give instead of a path.
SHIPPED_WEIGHTS = {"nnalf": DEFAULT_WEIGHTS}

InferenceMode = Literal["eager", "trace"]
Precision = Literal["fp32", "bf16"]
MemoryLayout = Literal["channels_last", "contiguous"]  # NHWC or NCHW tensors in memory
Device = str  # "cpu", "cuda", "cuda:N", or "auto" (CUDA when torch sees one, else the CPU)
Weighting = Literal["probability", "per_length"]
# "auto": ONNX Runtime on the CPU when it is installed (the faster, see shared/perception/nnalf_onnx.py),
# torch on CUDA or without it
Backend = Literal["auto", "torch", "onnxruntime"]
MIN_MASS_SHARE = 0.25  # a region with less of the largest one's probability mass is not a candidate
# [sensor px] segmented pieces at most this far apart count as one region: the crest band of a
# sharp corner breaks at its vertex (chosen on the rendered validation split, see the weights' README)
JOIN_GAP_PX = 25.0


def resolve_weights(weights: str | Path | None) -> Path:
    """The checkpoint file ``weights`` names: None the shipped default, a name of
    :data:`SHIPPED_WEIGHTS` that checkpoint, anything else a path."""
    if weights is None:
        return DEFAULT_WEIGHTS
    if isinstance(weights, str) and weights in SHIPPED_WEIGHTS:
        return SHIPPED_WEIGHTS[weights]
    return Path(weights)


# --- configuration -------------------------------------------------------------------------------


@dataclass(frozen=True)
class NnalfConfig:
    """The segmenter's architecture and input.

    ``input_size``: (width, height) the RGB image is resized to [px]. ``width``: the encoder's
    channel multiplier (1.0 = ResNet18's 64, 128, 256, 512). ``decoder_channels``: the UNet++
    nodes' channels on levels 0 (1/2 resolution) to 3 (1/16). ``head_channels``: the full-size
    block before the 1 x 1 head. ``highpass_sigma_px``: :class:`PerImageNormalise`'s low-pass scale
    in sensor pixels; ``log_scale``: the factor on the log ratio (to about unit spread).
    """

    input_size: tuple[int, int] = (128, 96)
    width: float = 0.5
    decoder_channels: tuple[int, int, int, int] = (16, 32, 64, 128)
    head_channels: int = 16
    deep_supervision: bool = False
    highpass_sigma_px: float = HIGHPASS_SIGMA_FULLRES_PX
    log_scale: float = 8.0

    def __post_init__(self) -> None:
        size = tuple(int(x) for x in self.input_size)
        if len(size) != 2 or min(size) < 32:
            raise ValueError(f"input_size must be (width, height) of at least 32 px, got {self.input_size}")
        object.__setattr__(self, "input_size", size)
        if not (math.isfinite(self.width) and 0.0 < self.width <= 4.0):
            raise ValueError(f"width must be in (0, 4], got {self.width}")
        dec = tuple(int(c) for c in self.decoder_channels)
        if len(dec) != 4 or min(dec) < 1:
            raise ValueError(f"decoder_channels must be 4 positive ints, got {self.decoder_channels}")
        object.__setattr__(self, "decoder_channels", dec)
        if self.head_channels < 1:
            raise ValueError(f"head_channels must be >= 1, got {self.head_channels}")
        if not (self.highpass_sigma_px > 0.0 and self.log_scale > 0.0):
            raise ValueError("highpass_sigma_px and log_scale must be positive")

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> NnalfConfig:
        unknown = set(data) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"unknown NnalfConfig fields {sorted(unknown)}")
        kwargs = dict(data)
        for key in ("input_size", "decoder_channels"):
            if key in kwargs:
                kwargs[key] = tuple(kwargs[key])
        return cls(**kwargs)


def _channels(base: int, width: float) -> int:
    """ResNet channels scaled by width, rounded to a multiple of 8 (at least 8)."""
    return max(8, round(base * width / 8.0) * 8)


# --- input normalisation -------------------------------------------------------------------------


_LOG1P_U8 = np.log(np.arange(256, dtype=np.float32) + np.float32(1.0))  # log(I + 1), float32


def _gaussian_taps(sigma: float) -> torch.Tensor:
    radius = max(1, math.ceil(3.0 * sigma))
    x = torch.arange(-radius, radius + 1, dtype=torch.float32)
    k = torch.exp(-0.5 * (x / sigma) ** 2)
    return k / k.sum()


class PerImageNormalise(nn.Module):
    """log(I + 1) minus its own Gaussian low-pass, per channel, times ``scale`` (fixed, no weights).

    Input: (N, 3, H, W) float RGB in 8-bit levels. The low-pass is computed at a quarter of the
    size (average pool, separable Gaussian, bilinear upsampling): the same result for so smooth a
    background estimate, at a fraction of the cost.
    """

    def __init__(self, sigma_px: float, scale: float, pool: int = 4) -> None:
        super().__init__()
        if sigma_px <= 0 or scale <= 0 or pool < 1:
            raise ValueError("sigma_px, scale and pool must be positive")
        self.pool = pool
        self.scale = float(scale)
        taps = _gaussian_taps(sigma_px / pool)
        self.radius = (taps.numel() - 1) // 2
        self.register_buffer("taps_x", taps.view(1, 1, 1, -1).repeat(3, 1, 1, 1), persistent=False)
        self.register_buffer("taps_y", taps.view(1, 1, -1, 1).repeat(3, 1, 1, 1), persistent=False)
        self._taps_np = taps.numpy()  # the same taps for numpy(), without a torch call per frame

    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        # Always fp32: a log ratio of a few percent is below bf16's resolution at log(255).
        with torch.autocast(rgb.device.type, enabled=False):
            return self._forward(rgb.float())

    def _forward(self, rgb: torch.Tensor) -> torch.Tensor:
        x = torch.log(rgb.clamp(min=0.0) + 1.0)
        low = F.avg_pool2d(x, self.pool, ceil_mode=True) if self.pool > 1 else x
        r = self.radius
        # Reflect padding needs a pad below the size: replicate the low-res image's edge instead.
        low = F.pad(low, (r, r, 0, 0), mode="replicate")
        low = F.conv2d(low, self.taps_x, groups=3)
        low = F.pad(low, (0, 0, r, r), mode="replicate")
        low = F.conv2d(low, self.taps_y, groups=3)
        if self.pool > 1:
            low = F.interpolate(low, size=x.shape[-2:], mode="bilinear", align_corners=False)
        return (x - low) * self.scale

    def numpy(self, rgb: np.ndarray) -> np.ndarray:
        """The same map of one (h, w, 3) uint8 frame with numpy and OpenCV, (3, h, w) float32 (to
        float32 rounding): how ONNX Runtime's segmenter feeds its network, where the graph's own
        log, pool and resize took three times as long."""
        if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
            raise ValueError(f"rgb must be (h, w, 3) uint8, got {rgb.dtype} {rgb.shape}")
        h, w = rgb.shape[:2]
        x = cv2.LUT(np.ascontiguousarray(rgb), _LOG1P_U8)  # log(I + 1) of each 8-bit level
        low = x
        k = self.pool
        if k > 1 and h % k == 0 and w % k == 0:  # whole windows: area resampling is their mean
            low = cv2.resize(x, (w // k, h // k), interpolation=cv2.INTER_AREA)
        elif k > 1:  # avg_pool2d with ceil_mode: a window cut by the edge averages what it covers
            rows, cols = np.arange(0, h, k), np.arange(0, w, k)
            sums = np.add.reduceat(np.add.reduceat(x, rows, axis=0), cols, axis=1)
            counts = np.minimum(k, h - rows)[:, None] * np.minimum(k, w - cols)[None, :]
            low = (sums / counts[..., None]).astype(np.float32)
        taps = self._taps_np
        low = cv2.sepFilter2D(low, cv2.CV_32F, taps, taps, borderType=cv2.BORDER_REPLICATE)
        if k > 1:  # OpenCV's linear resize has half-pixel centres and clamps, as torch's
            low = cv2.resize(low, (w, h), interpolation=cv2.INTER_LINEAR)
        out = (x - low) * np.float32(self.scale)
        return np.ascontiguousarray(out.transpose(2, 0, 1))


# --- encoder -------------------------------------------------------------------------------------


class BasicBlock(nn.Module):
    """ResNet's basic block: two 3 x 3 conv-BN with an identity (or 1 x 1 projection) shortcut."""

    def __init__(self, c_in: int, c_out: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(c_out)
        self.downsample: nn.Module | None = None
        if stride != 1 or c_in != c_out:
            self.downsample = nn.Sequential(
                nn.Conv2d(c_in, c_out, 1, stride, bias=False), nn.BatchNorm2d(c_out)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = F.relu(self.bn1(self.conv1(x)), inplace=True)
        out = self.bn2(self.conv2(out))
        return F.relu(out + identity, inplace=True)


class ResNet18Encoder(nn.Module):
    """ResNet18 without its classifier: feature maps at strides 2, 4, 8, 16, 32."""

    LAYERS: ClassVar[tuple[int, ...]] = (2, 2, 2, 2)

    def __init__(self, width: float = 1.0, in_channels: int = 3) -> None:
        super().__init__()
        c = [_channels(b, width) for b in (64, 64, 128, 256, 512)]
        self.out_channels: tuple[int, ...] = tuple(c)
        self.conv1 = nn.Conv2d(in_channels, c[0], 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(c[0])
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        layers = []
        c_in = c[0]
        for i, (c_out, n) in enumerate(zip(c[1:], self.LAYERS, strict=True)):
            blocks = [BasicBlock(c_in, c_out, 1 if i == 0 else 2)]
            blocks += [BasicBlock(c_out, c_out) for _ in range(n - 1)]
            layers.append(nn.Sequential(*blocks))
            c_in = c_out
        self.layer1, self.layer2, self.layer3, self.layer4 = layers
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        # Zero-init each block's last BN (Goyal et al. 2017): blocks start as identities.
        for m in self.modules():
            if isinstance(m, BasicBlock):
                nn.init.zeros_(m.bn2.weight)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        e0 = F.relu(self.bn1(self.conv1(x)), inplace=True)
        e1 = self.layer1(self.maxpool(e0))
        e2 = self.layer2(e1)
        e3 = self.layer3(e2)
        e4 = self.layer4(e3)
        return [e0, e1, e2, e3, e4]


# --- decoder -------------------------------------------------------------------------------------


class ConvBlock(nn.Sequential):
    """Two 3 x 3 conv-BN-ReLU (a UNet++ node's H)."""

    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__(
            nn.Conv2d(c_in, c_out, 3, 1, 1, bias=False),
            nn.BatchNorm2d(c_out),
            nn.ReLU(inplace=True),
            nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False),
            nn.BatchNorm2d(c_out),
            nn.ReLU(inplace=True),
        )


def _up(x: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """Nearest-neighbour upsampling to another map's size (sizes need not be powers of two)."""
    return F.interpolate(x, size=like.shape[-2:], mode="nearest")


class UNetPlusPlus(nn.Module):
    """UNet++ over a ResNet18 encoder; raw RGB (N, 3, H, W) in 8-bit levels -> logits (N, 1, H, W).

    In training mode with ``deep_supervision`` it returns the list of logits of X^{0,1}, X^{0,2},
    X^{0,3} and the final head (last); otherwise the final logits.
    """

    DEPTH: ClassVar[int] = 4  # decoder columns (the encoder has DEPTH + 1 levels)

    def __init__(self, config: NnalfConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config or NnalfConfig()
        self.normalise = self.normaliser(cfg)
        self.encoder = ResNet18Encoder(cfg.width)
        enc = self.encoder.out_channels
        dec = cfg.decoder_channels
        nodes: dict[str, nn.Module] = {}
        for j in range(1, self.DEPTH + 1):
            for i in range(self.DEPTH + 1 - j):
                below = enc[i + 1] if j == 1 else dec[i + 1]
                c_in = enc[i] + (j - 1) * dec[i] + below
                nodes[f"x_{i}_{j}"] = ConvBlock(c_in, dec[i])
        self.nodes = nn.ModuleDict(nodes)
        self.final = nn.Sequential(
            nn.Conv2d(dec[0], cfg.head_channels, 3, 1, 1, bias=False),
            nn.BatchNorm2d(cfg.head_channels),
            nn.ReLU(inplace=True),
            nn.Conv2d(cfg.head_channels, 1, 1),
        )
        self.aux_heads = (
            nn.ModuleList([nn.Conv2d(dec[0], 1, 1) for _ in range(self.DEPTH - 1)])
            if cfg.deep_supervision
            else None
        )
        # Start from a low contact prior (most pixels are background), for a calm first epoch.
        head = self.final[-1]
        assert isinstance(head, nn.Conv2d) and head.bias is not None
        nn.init.constant_(head.bias, -2.0)

    @staticmethod
    def normaliser(config: NnalfConfig) -> PerImageNormalise:
        """The fixed input normalisation of a network of ``config`` (it has no weights)."""
        w_in, _ = config.input_size
        return PerImageNormalise(config.highpass_sigma_px * w_in / SENSOR_SIZE[0], config.log_scale)

    def forward(self, rgb: torch.Tensor) -> torch.Tensor | list[torch.Tensor]:
        return self.trunk(self.normalise(rgb))

    def trunk(self, x: torch.Tensor) -> torch.Tensor | list[torch.Tensor]:
        """The network after its fixed input normalisation: :class:`PerImageNormalise`'s map in."""
        feats = self.encoder(x)
        grid: dict[tuple[int, int], torch.Tensor] = {(i, 0): f for i, f in enumerate(feats)}
        for j in range(1, self.DEPTH + 1):
            for i in range(self.DEPTH + 1 - j):
                same = [grid[(i, k)] for k in range(j)]
                up = _up(grid[(i + 1, j - 1)], same[0])
                grid[(i, j)] = self.nodes[f"x_{i}_{j}"](torch.cat([*same, up], dim=1))
        size = x.shape[-2:]
        top = F.interpolate(grid[(0, self.DEPTH)], size=size, mode="bilinear", align_corners=False)
        logits = self.final(top)
        if self.training and self.aux_heads is not None:
            aux = [
                F.interpolate(head(grid[(0, j)]), size=size, mode="bilinear", align_corners=False)
                for j, head in zip(range(1, self.DEPTH), self.aux_heads, strict=True)
            ]
            return [*aux, logits]
        return logits


def parameter_count(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


# --- pre-processing ------------------------------------------------------------------------------


def check_rgb(rgb: np.ndarray) -> np.ndarray:
    """Validate a sensor RGB frame: (H, W, 3) uint8."""
    if not isinstance(rgb, np.ndarray):
        raise ValueError(f"rgb must be a numpy array, got {type(rgb).__name__}")
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(
            f"NNaLF takes the raw RGB tactile image, (H, W, 3) uint8; got {rgb.dtype} {rgb.shape}"
            + (" (a depth image: use a classical extractor)" if rgb.ndim == 2 else "")
        )
    if min(rgb.shape[:2]) < 16:
        raise ValueError(f"rgb must be at least 16 x 16 px, got {rgb.shape}")
    return rgb


def resize_rgb(rgb: np.ndarray, input_size: tuple[int, int]) -> np.ndarray:
    """The RGB frame at the network's input size, uint8 (area interpolation, as in training)."""
    img = check_rgb(rgb)
    w, h = input_size
    if img.shape[1] == w and img.shape[0] == h:
        return np.ascontiguousarray(img)
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)


def resize_mask(mask: np.ndarray, input_size: tuple[int, int]) -> np.ndarray:
    """A 0/1 mask at the input size as the covered share of each pixel, float32 in [0, 1]."""
    m = np.asarray(mask)
    if m.ndim != 2:
        raise ValueError(f"mask must be 2-D, got shape {m.shape}")
    return cv2.resize(m.astype(np.float32), tuple(input_size), interpolation=cv2.INTER_AREA)


def _memory_format(layout: MemoryLayout) -> torch.memory_format:
    if layout == "channels_last":
        return torch.channels_last
    if layout == "contiguous":
        return torch.contiguous_format
    raise ValueError(f"layout must be 'channels_last' or 'contiguous', got {layout!r}")


def resolve_device(device: Device = "cpu") -> torch.device:
    """The torch device for "cpu", "cuda", "cuda:N" or "auto" (CUDA when torch sees one);
    ValueError for CUDA when torch has none, or for anything else."""
    if not isinstance(device, str):
        raise ValueError(f"device must be 'auto', 'cpu', 'cuda' or 'cuda:N', got {device!r}")
    name = device.strip().lower()
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cpu":
        return torch.device("cpu")
    index = name.removeprefix("cuda:") if name.startswith("cuda:") else ("" if name == "cuda" else None)
    if index is None or not (index == "" or index.isdigit()):
        raise ValueError(f"device must be 'auto', 'cpu', 'cuda' or 'cuda:N', got {device!r}")
    if not torch.cuda.is_available():
        raise ValueError(
            f"device {device!r} asked for, but torch sees no CUDA device "
            f"(torch {torch.__version__}, CUDA build {torch.version.cuda or 'none'}): use 'cpu' or 'auto'"
        )
    if index and int(index) >= torch.cuda.device_count():
        raise ValueError(f"device {device!r}: torch sees {torch.cuda.device_count()} CUDA device(s)")
    return torch.device(name)


def to_tensor(images: np.ndarray, layout: MemoryLayout = "channels_last") -> torch.Tensor:
    """(N, H, W, 3) or (H, W, 3) uint8 -> (N, 3, H, W) float32, in channels_last (NHWC) memory
    by default, the images' own order, or contiguous (NCHW)."""
    arr = images[None] if images.ndim == 3 else images
    t = torch.from_numpy(np.ascontiguousarray(arr)).permute(0, 3, 1, 2).float()
    return t.contiguous(memory_format=_memory_format(layout))


# --- line from probabilities ---------------------------------------------------------------------


def line_from_probability(
    prob: np.ndarray,
    image_size: tuple[int, int] = SENSOR_SIZE,
    threshold: float = 0.5,
    min_area_px: float = 150.0,
    weighting: Weighting = "per_length",
    min_mass_share: float = MIN_MASS_SHARE,
    join_gap_px: float = JOIN_GAP_PX,
) -> ContourLine | None:
    """The weighted line of the segmented region nearest the image centre, in sensor pixels.

    ``prob`` (h, w) float at the network's size; ``image_size`` = (width, height) of the sensor
    image the line is mapped to. Regions: the 8-connected components above ``threshold``, pieces
    up to ``join_gap_px`` sensor pixels apart joined into one (0: none joined); those
    of at least ``min_area_px`` (sensor pixels) and ``min_mass_share`` of the largest probability
    mass are candidates, and the one nearest the image centre (its nearest pixel) is the target,
    the dataset's (and a follower's) rule. None without a candidate. Weights of its pixels:
    ``"probability"``, or ``"per_length"`` (default): the probability over the region's local
    half-width (the largest distance-to-boundary within that reach), so that every cross-section
    of the region counts about the same and the line follows the contour's length rather than
    its area (a corner's wider arm no longer pulls the line toward itself).
    """
    p = np.asarray(prob, dtype=np.float32)
    if p.ndim != 2:
        raise ValueError(f"prob must be 2-D, got shape {p.shape}")
    if not 0.0 < threshold < 1.0:
        raise ValueError(f"threshold must be in (0, 1), got {threshold}")
    if weighting not in ("probability", "per_length"):
        raise ValueError(f"weighting must be 'probability' or 'per_length', got {weighting!r}")
    if not (math.isfinite(join_gap_px) and join_gap_px >= 0.0):
        raise ValueError(f"join_gap_px must be >= 0, got {join_gap_px}")
    h, w = p.shape
    sx, sy = image_size[0] / w, image_size[1] / h
    binary = (p > threshold).astype(np.uint8)
    if int(binary.sum()) * sx * sy < min_area_px:
        return None
    n, labels = cv2.connectedComponents(binary, connectivity=8)
    reach = round(0.5 * join_gap_px / sx)  # each piece grown by half the gap, at the input's size
    if n > 2 and reach > 0:  # pieces (one region, most frames, needs no grouping): join close ones
        disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * reach + 1, 2 * reach + 1))
        n, labels = cv2.connectedComponents(cv2.dilate(binary, disc), connectivity=8)
        labels *= binary  # the regions are the segmented pixels of each group
    if n > 2:
        flat = labels.ravel()
        mass = np.bincount(flat, weights=p.ravel(), minlength=n)
        area = np.bincount(flat, minlength=n) * (sx * sy)
        mass[0] = 0.0
        candidate = (area >= min_area_px) & (mass >= min_mass_share * mass.max())
        candidate[0] = False
        if not candidate.any():
            return None
        v, u = np.mgrid[0:h, 0:w]
        radius = np.hypot((u + 0.5) * sx - 0.5 * image_size[0], (v + 0.5) * sy - 0.5 * image_size[1])
        nearest = np.full(n, np.inf)
        np.minimum.at(nearest, flat, radius.ravel())
        nearest[~candidate] = np.inf
        keep = (labels == int(np.argmin(nearest))).astype(np.uint8)
    else:
        keep = binary
    weights = np.where(keep > 0, p.astype(float), 0.0)
    if weighting == "per_length":
        inside = cv2.distanceTransform(keep, cv2.DIST_L2, 3)
        reach = math.ceil(float(inside.max()))
        disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * reach + 1, 2 * reach + 1))
        half_width = cv2.dilate(inside, disc)
        weights /= np.maximum(half_width, 0.5)
    # Pixel centres of the small image in the sensor's pixel coordinates.
    try:
        return fit_line_grid(weights, (np.arange(w) + 0.5) * sx - 0.5, (np.arange(h) + 0.5) * sy - 0.5)
    except ValueError:
        return None


# --- checkpoints ---------------------------------------------------------------------------------


def save_segmenter(
    path: str | Path, model: UNetPlusPlus, metrics: Mapping[str, Any] | None = None, half: bool = True
) -> None:
    """Write an inference checkpoint: config, state dict (floats in fp16 if ``half``), metrics."""
    state = {
        k: (v.detach().to("cpu", torch.float16) if half and v.is_floating_point() else v.detach().cpu())
        for k, v in model.state_dict().items()
    }
    torch.save(
        {
            "format": CHECKPOINT_FORMAT,
            "version": CHECKPOINT_VERSION,
            "config": model.config.to_json(),
            "state_dict": state,
            "metrics": dict(metrics or {}),
        },
        Path(path),
    )


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """The raw contents of an inference checkpoint (checked), tensors on the CPU."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"no NNaLF checkpoint at {p}")
    data = torch.load(p, map_location="cpu", weights_only=True)
    if not isinstance(data, dict) or data.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{p} is not an NNaLF segmenter checkpoint")
    if int(data.get("version", 0)) > CHECKPOINT_VERSION:
        raise ValueError(f"{p} has checkpoint version {data['version']}, newer than this code's")
    return data


def load_segmenter(path: str | Path = DEFAULT_WEIGHTS) -> UNetPlusPlus:
    """The segmenter of an inference checkpoint, in fp32, in eval mode."""
    data = load_checkpoint(path)
    model = UNetPlusPlus(NnalfConfig.from_json(data["config"]))
    state = {k: (v.float() if v.is_floating_point() else v) for k, v in data["state_dict"].items()}
    model.load_state_dict(state)
    model.eval()
    return model
