"""A pixel pathway trained by the WAM's losses: tokens of the current frame (ours, not the paper's).

    enc = PixelEncoder(cfg)                  # cfg.pixel_widths non-empty
    tokens = enc(pixels)                     # (B, 3, H, n*W) in [0, 1] -> (B, n * tokens_per_camera, D)

The paper's experts see the current frame only through the frozen VAE latent, as RoPE-positioned
tokens whose values carry no position of their own. At our scale that latent keeps small objects
poorly, and the policies learnt on it memorise the training layouts instead of reading where the
object is (docs/history.md). This pathway hands the experts the positions directly: per
camera, a small convolutional encoder (stride-2 3x3 convolutions with GroupNorm and GELU, over
RGB plus two coordinate channels), a 1x1 convolution to K keypoint maps, and a spatial softmax
that turns each map into its expected image coordinates (x, y) in [-1, 1] (Levine et al. 2016;
robomimic's image encoders end so). The 2K coordinates become one context token per camera at the
text width, read by both experts' cross-attention in every block, like the state token.
Everything is trained end to end by the WAM's losses.

`pixel_shift` > 0 shifts each camera's image by up to that many pixels in training (replicate
padding, a random integer offset per sample and camera; DrQ's augmentation), never in eval.
`pixel_film` conditions every convolution stage on the instruction (FiLM, Perez et al. 2018; RT-1
conditions its image encoder so): a linear map of the instruction's sentence vector (the masked
mean of its MiniLM token states, the pooling MiniLM's sentence embedding uses) gives a per-channel
scale and shift after each GroupNorm (on the ImageNet backbone: after its stem's normalization
and each kept block), zero at initialisation (the unconditioned pathway). The keypoints can then
find the object the instruction names among others (multi-pick). A mean over a whole sentence
says little of which of its clauses comes first, and multi-goal names its goals in order: with
`pixel_film_phases` = P the vector is instead the mean of the token states of one clause, encoded
on its own (text.split_clauses: "put the A in the B, the C in the D and ..." names goal k in
clause k), the clause of the grasp phase (0 while heading for the episode's first grasp, 1 for
the second, ..., up to P - 1: the holds the gripper has completed so far, waypoints.GraspPhase,
read from the gripper's opening per frame in training and per call by the policy). The batch
carries it ("film"; model/training/wam_data.py), the policy computes it (model/policy/policy.py).
`pixel_depth` makes the pathway an RGB-D encoder (a labelled arm: the paper's model sees RGB
only): the cameras' depth (preprocess.depth_input, log metres) is a fourth input channel, shifted
with the image; the augmentations change the RGB alone (a replaced background keeps its
geometry). The conv backbone reads it as one more input channel, the ImageNet one through a
zero-initialised convolution added to its stem's (pretrained.py).
With `pixel_waypoints` > 0 the pathway also holds the waypoint head (`waypoint_head`,
model/network/waypoints.py) that reads its keypoints, so the head's parameters have one name
whatever the other flags: training only unless `pixel_waypoint_input` makes its prediction one
more token (then deployed).
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from .cameras import CameraRig
from .config import ModelConfig
from .layers import film_stage
from .pretrained import CHANNELS as PRETRAINED_CHANNELS
from .pretrained import EfficientNetLite0Stages
from .waypoints import WaypointHead, waypoint_width

SEG_CLASSES = 3  # pixel_seg's classes: 0 the background (schema.BACKGROUND_CLASSES), 1 an object, 2 the robot


def instruction_vector(text: torch.Tensor, text_mask: torch.Tensor) -> torch.Tensor:
    """(B, L, Dt) token states, (B, L) bool -> (B, Dt): their mean over the unpadded tokens."""
    m = text_mask.to(text.dtype)[..., None]
    return (text * m).sum(1) / m.sum(1).clamp_min(1.0)


def _groups(channels: int) -> int:
    return next(g for g in (8, 4, 2, 1) if channels % g == 0)


def _coords(h: int, w: int, like: torch.Tensor) -> torch.Tensor:
    """(2, h, w): the (y, x) coordinate of every pixel centre in [-1, 1]."""
    ys = torch.linspace(-1.0, 1.0, h, device=like.device, dtype=like.dtype)
    xs = torch.linspace(-1.0, 1.0, w, device=like.device, dtype=like.dtype)
    return torch.stack(torch.meshgrid(ys, xs, indexing="ij"))


class SpatialSoftmax(nn.Module):
    """(B, K, h, w) maps -> (B, K, 2) expected (x, y) under each map's softmax; learnt temperature."""

    def __init__(self):
        super().__init__()
        self.log_temperature = nn.Parameter(torch.zeros(()))

    def forward(self, maps: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
        """bias (B, 1, h, w): added to every map's logits after the temperature (a log-mask), or None."""
        h, w = maps.shape[-2:]
        logits = maps.flatten(2) / self.log_temperature.exp()
        attn = (logits if bias is None else logits + bias.flatten(2)).softmax(-1)  # (B, K, h*w)
        yx = _coords(h, w, maps).flatten(1)  # (2, h*w)
        expected = attn @ yx.T  # (B, K, 2) as (y, x)
        return expected.flip(-1)  # (x, y)


def conv_features(widths: tuple[int, ...], depth: bool = False) -> nn.Sequential:
    """Stride-2 3x3 convolutions with GroupNorm and GELU over RGB (and with `depth` the depth
    channel) + (y, x) coordinates (5 or 6 channels)."""
    layers, c_in = [], 3 + int(depth) + 2
    for c in widths:
        layers += [nn.Conv2d(c_in, c, 3, stride=2, padding=1), nn.GroupNorm(_groups(c), c), nn.GELU()]
        c_in = c
    return nn.Sequential(*layers)


def run_features(features: nn.Sequential, x: torch.Tensor, film: torch.Tensor | None) -> torch.Tensor:
    """`features` (conv_features) over x; film (B, 2 * sum(widths)): per stage a per-channel
    (scale, shift) applied after its GroupNorm as x * (1 + scale) + shift, or None."""
    if film is None:
        return features(x)
    for i in range(0, len(features), 3):
        conv, norm, act = features[i: i + 3]
        x, film = film_stage(norm(conv(x)), film)
        x = act(x)
    return x


def film_projection(widths: tuple[int, ...], text_dim: int) -> nn.Linear | None:
    """Instruction vector (B, text_dim) -> every stage's (scale, shift); zero-initialised. None
    when text_dim is 0 (no FiLM)."""
    if not text_dim:
        return None
    proj = nn.Linear(text_dim, 2 * sum(widths))
    nn.init.zeros_(proj.weight)
    nn.init.zeros_(proj.bias)
    return proj


def with_coords(x: torch.Tensor) -> torch.Tensor:
    """(B, 3, H, W) in [0, 1] -> (B, 5, H, W): RGB in [-1, 1] and the pixel coordinates; a fourth
    input channel (pixel_depth's, already scaled) is kept as it is, before the coordinates."""
    B, _, H, W = x.shape
    return torch.cat([x[:, :3] * 2.0 - 1.0, x[:, 3:], _coords(H, W, x).expand(B, -1, -1, -1)], dim=1)


def _film(proj: nn.Linear | None, instruction: torch.Tensor | None) -> torch.Tensor | None:
    if proj is None:
        return None
    if instruction is None:
        raise ValueError("this pixel pathway is conditioned on the instruction (pixel_film): pass its vector")
    return proj(instruction.to(proj.weight.dtype))


class CameraEncoder(nn.Module):
    """(B, 3, H, W) in [0, 1] (with `depth`, (B, 4, H, W): the depth channel last) (and the
    instruction vector (B, text_dim) with FiLM) -> (B, 2K) keypoint coordinates of one camera."""

    def __init__(self, widths: tuple[int, ...], keypoints: int, text_dim: int = 0, backbone: str = "conv",
                 depth: bool = False):
        super().__init__()
        self.pretrained = backbone != "conv"
        if self.pretrained:  # ImageNet stages in place of the convolutions (model/network/pretrained.py)
            self.features = EfficientNetLite0Stages(frozen=backbone.endswith("-frozen"), depth=depth)
            self.film = film_projection(self.features.stage_channels, text_dim)
        else:
            self.features = conv_features(widths, depth)
            self.film = film_projection(widths, text_dim)
        self.keypoints = nn.Conv2d(feature_channels(widths, backbone), keypoints, 1)
        self.softmax = SpatialSoftmax()

    def forward(self, x: torch.Tensor, instruction: torch.Tensor | None = None,
                maps: list[torch.Tensor] | None = None, gate: nn.Module | None = None) -> torch.Tensor:
        """maps: a list that the last stage's feature maps (B, widths[-1], h, w) are appended to.
        gate: a segmentation head (pixel_seg_gate) whose log-probability that a cell is not
        background, detached, is added to every keypoint's logits."""
        film = _film(self.film, instruction)
        f = self.features(x, film) if self.pretrained else run_features(self.features, with_coords(x), film)
        if maps is not None:
            maps.append(f)
        return self.softmax(self.keypoints(f), foreground_log_prob(gate, f)).flatten(1)  # (B, 2K)


def foreground_log_prob(head: nn.Module | None, maps: torch.Tensor) -> torch.Tensor | None:
    """(B, c, h, w) feature maps -> (B, 1, h, w) log(1 - p(background)) under a SEG_CLASSES head,
    detached (only the segmentation loss trains the head), or None without a head."""
    if head is None:
        return None
    log_p = head(maps).detach().float().log_softmax(1)
    return log_p[:, 1:].logsumexp(1, keepdim=True).to(maps.dtype)


def scale_grad(x: torch.Tensor, scale: float) -> torch.Tensor:
    """x in the forward pass; its gradient times `scale` in the backward pass."""
    if scale == 1.0:
        return x
    return x * scale + x.detach() * (1.0 - scale)


def feature_channels(widths: tuple[int, ...], backbone: str) -> int:
    """Channels of a camera encoder's last feature maps."""
    return widths[-1] if backbone == "conv" else PRETRAINED_CHANNELS


def random_shift(x: torch.Tensor, pad: int) -> torch.Tensor:
    """(B, C, H, W) -> the same images shifted by a random integer offset in [-pad, pad] per sample
    and axis, edges replicated (DrQ). Draws from torch's global generator."""
    return shift_with_offset(x, pad)[0]


def shift_with_offset(x: torch.Tensor, pad: int) -> tuple[torch.Tensor, torch.Tensor]:
    """`random_shift`, and (B, 2) how far each image's content moved, in image coordinates
    ([-1, 1] across the pixel centres, x then y): what a point seen in the shifted image must be
    moved back by to lie where the camera saw it."""
    B, _, H, W = x.shape
    padded = F.pad(x, (pad, pad, pad, pad), mode="replicate")
    offset = torch.randint(0, 2 * pad + 1, (B, 2), device=x.device)  # (dx, dy) into the padded image
    ys = torch.arange(H, device=x.device)[None, :] + offset[:, 1:2]  # (B, H)
    xs = torch.arange(W, device=x.device)[None, :] + offset[:, 0:1]  # (B, W)
    rows = padded.gather(2, ys[:, None, :, None].expand(B, x.shape[1], H, padded.shape[-1]))
    moved = (pad - offset).to(x.dtype) * 2 / torch.tensor([max(W - 1, 1), max(H - 1, 1)], dtype=x.dtype, device=x.device)
    return rows.gather(3, xs[:, None, None, :].expand(B, x.shape[1], H, W)), moved


class PixelEncoder(nn.Module):
    """One keypoint encoder per camera of the mosaic, one context token each; with
    pixel_waypoints, the waypoint head on their keypoints."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cameras = len(cfg.cameras)
        self.shift = cfg.pixel_shift
        self.detach = cfg.pixel_detach  # the tokens carry no gradient back into the keypoints
        self.waypoint_input = cfg.pixel_waypoint_input
        k, dim, film = cfg.pixel_keypoints, cfg.text_dim, cfg.text_dim if cfg.pixel_film else 0
        # Construction order is init order (PyTorch's default init draws module by module from the
        # global generator): encoders, token maps, head, head token map, so a seed's weights stay put.
        self.channels = 3 + int(cfg.pixel_depth)  # RGB, and pixel_depth's channel (preprocess.depth_input)
        self.encoders = nn.ModuleList(CameraEncoder(cfg.pixel_widths, k, film, cfg.pixel_backbone, cfg.pixel_depth)
                                      for _ in cfg.cameras)
        self.proj = nn.ModuleList(nn.Linear(2 * k, dim) for _ in cfg.cameras)
        # The waypoint head (model/network/waypoints.py): training only, unless pixel_waypoint_input
        # makes its prediction one more token (through waypoint_proj).
        self.waypoint_head = (WaypointHead(len(cfg.cameras) * 2 * k, rays=len(cfg.cameras) if cfg.pixel_waypoint_rays else 0,
                                           rotation=cfg.pixel_waypoint_rot, yaw=cfg.pixel_waypoint_yaw)
                              if cfg.pixel_waypoints else None)
        self.waypoint_proj = (nn.Linear(waypoint_width(cfg.pixel_waypoint_rot, cfg.pixel_waypoint_yaw), dim)
                              if cfg.pixel_waypoint_input else None)
        # pixel_fuse: the last stage's feature maps, pooled to the video expert's token grid, become
        # (or are added to) its current-frame tokens, so that the world model's losses train the
        # convolutions the keypoints read (model/network/wam.py _video_parts).
        self.fuse = cfg.pixel_fuse
        self.fuse_grad = float(cfg.pixel_fuse_grad)
        self.grid = cfg.token_grid
        self.fuse_proj = nn.Linear(feature_channels(cfg.pixel_widths, cfg.pixel_backbone), cfg.video_dim) if cfg.pixel_fuse != "none" else None
        if cfg.pixel_fuse == "add":  # starts as the latent's tokens alone
            nn.init.zeros_(self.fuse_proj.weight)
            nn.init.zeros_(self.fuse_proj.bias)
        # pixel_waypoint_rays: the cameras' rays for the state's arm pose (model/network/cameras.py)
        self.rig = CameraRig(len(cfg.cameras), cfg.state_dim, cfg.tcp_columns) if cfg.pixel_waypoint_rays else None
        # pixel_seg (training only): per camera, its last feature maps -> background / object / robot
        channels = feature_channels(cfg.pixel_widths, cfg.pixel_backbone)
        self.seg_heads = (nn.ModuleList(nn.Conv2d(channels, SEG_CLASSES, 1) for _ in cfg.cameras)
                          if cfg.pixel_seg > 0 else None)
        # pixel_seg_gate: the keypoints attend only where that head sees the object or the robot
        self.seg_gate = cfg.pixel_seg_gate

    def forward(self, pixels: torch.Tensor | None, dtype=None, instruction: torch.Tensor | None = None,
                state: torch.Tensor | None = None) -> torch.Tensor:
        """pixels (B, 3, H, n*W), with pixel_depth (B, 4, H, n*W) (the depth channel last,
        preprocess.depth_input) -> (B, n (+ 1), Dt): one token per camera in mosaic order (and
        the predicted waypoints' with pixel_waypoint_input), at the text width. instruction: the
        sentence vector (B, text_dim) of `instruction_vector`, needed with pixel_film only; state:
        the normalized robot state (B, S), needed with pixel_waypoint_rays only."""
        return self.encode(pixels, dtype, instruction, state)[0]

    def encode(self, pixels: torch.Tensor | None, dtype=None, instruction: torch.Tensor | None = None,
               state: torch.Tensor | None = None, seg: torch.Tensor | None = None, losses: dict | None = None
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        """(the tokens of `forward`, the keypoint coordinates (B, n * 2K) of every camera, the
        waypoint head's prediction (B, 6) with pixel_waypoint_input, else None, the current-frame
        tokens (B, gh * gw, Dv) at the video width with pixel_fuse, else None). The prediction
        keeps its gradient (for the waypoint loss); the token that maps it is detached with
        pixel_detach. A training-only head is not run here: the WAM's loss runs it on the
        keypoints (GeoSemWAM._waypoint_prediction). seg (B, H, n*W): the frame's classes
        (pixel_seg; data.assemble_batch), shifted with the images; then the pathway's segmentation
        loss goes into losses["pixel_seg"]."""
        if pixels is None:
            raise ValueError("this model has a pixel pathway (pixel_widths): pass the current frame's pixels")
        if pixels.shape[1] != self.channels:
            raise ValueError(f"this pixel pathway reads {self.channels} channels (RGB{' and depth' if self.channels > 3 else ''}), "
                             f"got {pixels.shape[1]}")
        views = pixels.to(dtype or pixels.dtype).chunk(self.cameras, dim=-1)  # n x (B, 3, H, W)
        if seg is not None:  # the classes ride along as a fourth channel, so that they shift with the image
            views = [torch.cat([v, s[:, None].to(v.dtype)], 1) for v, s in zip(views, seg.chunk(self.cameras, dim=-1))]
        moved = None  # (B, n, 2): how far the random shift moved each view's content
        if self.training and self.shift > 0:
            views, moved = zip(*(shift_with_offset(v, self.shift) for v in views))
            moved = torch.stack(moved, dim=1)
        labels = None if seg is None else [v[:, -1].round().long() for v in views]  # n x (B, H, W)
        views = views if seg is None else [v[:, :-1] for v in views]
        grids = [] if self.fuse_proj is not None or labels is not None else None
        gates = self.seg_heads if self.seg_gate else [None] * self.cameras
        points = [enc(v, instruction, grids, gate) for enc, v, gate in zip(self.encoders, views, gates)]  # n x (B, 2K)
        if labels is not None:
            losses["pixel_seg"] = self.segmentation_loss(grids, labels)
        read = [k.detach() for k in points] if self.detach else points
        tokens, keypoints = torch.stack([p(k) for p, k in zip(self.proj, read)], dim=1), torch.cat(points, dim=1)
        way = None
        if self.waypoint_input:
            cameras = self.rig(state) if self.rig is not None else None
            way = self.waypoint_head(keypoints, cameras, moved)  # (B, 6); the waypoint loss trains the pathway through it
            tokens = torch.cat([tokens, self.waypoint_proj(way.detach() if self.detach else way)[:, None]], dim=1)
        return tokens, keypoints, way, self._grid_tokens(grids if self.fuse_proj is not None else None)

    def segmentation_loss(self, maps: list[torch.Tensor], labels: list[torch.Tensor]) -> torch.Tensor:
        """pixel_seg: n x (B, c, h, w) last-stage maps, n x (B, H, W) classes -> the cross-entropy
        of each camera's 1x1 map to SEG_CLASSES logits, upsampled bilinearly to the image, averaged."""
        if self.seg_heads is None:
            raise ValueError("this pixel pathway has no segmentation head (pixel_seg)")
        return torch.stack([F.cross_entropy(F.interpolate(head(m), size=tuple(y.shape[-2:]), mode="bilinear",
                                                          align_corners=False), y)
                            for head, m, y in zip(self.seg_heads, maps, labels)]).mean()

    def _grid_tokens(self, grids: list[torch.Tensor] | None) -> torch.Tensor | None:
        """n x (B, c, h, w) last-stage maps -> (B, gh * gw, Dv): each camera's pooled to its
        (gh, gw / n) columns of the token grid, side by side as in the mosaic, row-major."""
        if grids is None:
            return None
        gh, gw = self.grid
        grids = [scale_grad(g, self.fuse_grad) for g in grids]
        pooled = torch.cat([F.adaptive_avg_pool2d(g, (gh, gw // self.cameras)) for g in grids], dim=-1)
        return self.fuse_proj(pooled.flatten(2).transpose(1, 2))
