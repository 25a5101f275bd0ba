#!/usr/bin/env python3
"""The scipad training step in PyTorch: a reference to compare the burn step against.

A layer-by-layer port of what the Rust code builds and times in
crates/scipad-train/benches/train_step.rs (Trainer::train_step with the default
configuration, crates/scipad-train/default.toml):

  - DepthNet (crates/scipad-model/src/depth_net.rs, resnet.rs, depth_decoder.rs): torchvision
    ResNet-18 (v1.5, BN after every conv, kaiming fan-out init) on (x - 0.45) / 0.225, and
    Monodepth2's decoder: reflection-padded 3x3 convs (+ bias) with ELU, nearest x2
    upsampling, U-Net skips, sigmoid disparities at scales 0..3.
  - PoseNet `scipad` (pose_scipad/net.rs, frozen.rs, caffe.rs, points.rs, pca.rs, hpei.rs,
    decoder.rs): semantic ResNet-18 on the 6-channel pair in temporal order; frozen ResNet-50
    (conv1..layer3, inference-mode BN, no autograd, run on frame 0 and on the source, once per
    pair) -> CAFFE (windows 9/5/3, cosine affinities from d^2 shifted slices of the
    zero-padded reference, softmax, soft-argmax flow (dy, dx), confidence = max affinity x max
    probability; all outside autograd like Rust's `level_flow`) -> point cloud of DepthNet's
    detached scale-0 depth (K^-1 back-projection, bilinear resize align_corners=True to
    H/4, H/8, H/16) -> PCA (per-sample min-max, F_p = C * (f(S_r) + f(S_a)) + g(P), f and g
    Conv1x1 -> ReLU -> BN -> Conv1x1, shared over levels, embed 96) -> HPEI (gates init 0,
    1x1 reduce, 3x3 pad-1 conv, ReLU, 2x2 avg pool) -> decoder (1x1 conv 512->256, ReLU,
    global mean, 256->64 ReLU ->6, x 0.01).
  - PoseNet `baseline` (pose_baseline.rs, pose_decoder.rs): ResNet-18 with a 6-channel conv1,
    Monodepth2's PoseDecoder (squeeze 1x1, two 3x3 zero-padded convs, 1x1 to 6, mean, x 0.01).
  - Geometry (crates/scipad-geometry): Monodepth2's BackprojectDepth / Project3D (eps 1e-7,
    (p / (size - 1) - 0.5) * 2), transformation_from_parameters (inverted for frame -1),
    grid_sample bilinear, border padding, align_corners=True.
  - Objective (crates/scipad-objective): per scale, disparity upsampled to full resolution
    (bilinear, align_corners=False), disp_to_depth(0.1, 100), 0.85 SSIM (3x3 avg pool over a
    1-pixel reflection pad) + 0.15 L1, automasking (identity errors computed once, + 1e-5
    randn per scale, identity first in the min), per-pixel min over sources, mean; edge-aware
    smoothness of the mean-normalised disparity at its own scale against the target resized
    bilinear (align_corners=False, no antialias), weight 1e-3 / 2^s; mean over the 4 scales.
  - Step (crates/scipad-train/src/step.rs, trainer.rs): DepthNet on the (augmented, here
    identical) frame 0, PoseNet on frame 0 and each source (-1, +1), the loss on the plain
    frames; the 4 metrics read back to the host before backward (Rust checks the loss is
    finite); Adam lr 1e-4, betas (0.9, 0.999), eps 1e-8, no weight decay; BN in training mode
    (batch statistics) everywhere except the frozen ResNet-50. Colour augmentation is not part
    of the step (it happens in the data loader; the bench's batch has frames_aug == frames).
  - Timed step = host->device upload of the batch (Rust uploads frames, frames_aug, K, K^-1
    inside train_step) + forward + metric read-back + backward + Adam + device sync.

Parameter counts of the Rust model (full size), from the hand-worked constants asserted by
crates/scipad-model/tests/params.rs and tests/pose_scipad_full.rs (read, not run; the
script checks its own modules against them and fails the JSON field `param_counts_match`
otherwise):
  DepthNet                 14,329,236 trainable, 0 frozen
                           (ResNet-18 w/o fc 11,176,512 + decoder 3,152,724)
  SCIPaD PoseNet           12,946,409 trainable, 8,543,296 frozen
                           (ResNet-18 6-ch 11,185,920 + PCA 19,680 + HPEI 1,592,643
                            + decoder 148,166; frozen ResNet-50 conv1..layer3 8,543,296)
  Baseline PoseNet         12,498,950 trainable, 0 frozen
                           (ResNet-18 6-ch 11,185,920 + PoseDecoder 1,313,030)
BatchNorm running statistics are buffers, not counted (as scipad_model::params).

Known differences from the Rust bench (none changes the amount of work):
  - the batch uses the same formula (0.5 + 0.3 sin(0.07 x) cos(0.05 y) + 0.1 u, shifts
    0 / -2 / +2) but u comes from torch's generator, not the Rust xorshift;
  - weights are initialised by PyTorch (same distributions as burn, different numbers);
  - nearest x2 upsampling is F.interpolate (Rust: reshape + expand; same values/gradient);
    bilinear resizes are F.interpolate (Rust: two matmuls with interpolation matrices);
  - --dtype bf16 is torch.autocast (convs AND linears/matmuls in bf16, BN/activations then
    run on bf16 tensors); the Rust bf16 mode (run.precision, scipad_model::precision) casts
    only the convolutions and returns float32. --dtype bf16-conv reproduces the Rust mode.

Usage: train_step.py [--pose scipad|baseline] [--height 192] [--width 640] [--batch 8]
                     [--warmup 3] [--steps 10] [--device cuda|cpu]
                     [--compile none|default|reduce-overhead|max-autotune] [--channels-last]
                     [--tf32 on|off] [--dtype fp32|bf16|bf16-conv] [--json FILE] [--check-learning]
Needs only Python 3 and torch.
"""

import argparse
import json
import math
import os
import platform
import sys
import time
import traceback

import torch  # noqa: E402
import torch.nn as nn  # noqa: E402
import torch.nn.functional as F  # noqa: E402

# ----------------------------------------------------------------------------------------
# Reference parameter counts of the Rust model (see the module docstring).
RUST_PARAM_COUNTS = {
    "depth": {"trainable": 14_329_236, "frozen": 0},
    "pose_scipad": {"trainable": 12_946_409, "frozen": 8_543_296},
    "pose_baseline": {"trainable": 12_498_950, "frozen": 0},
}

INPUT_MEAN, INPUT_STD = 0.45, 0.225
MIN_DEPTH, MAX_DEPTH = 0.1, 100.0
POSE_OUTPUT_SCALE = 0.01
NUM_SCALES = 4


# ------------------------------------------------------- conv precision (precision.rs)
CONV_DTYPE = None  # --dtype bf16-conv: every convolution in bf16, float32 in and out


class Conv2d(nn.Conv2d):
    """nn.Conv2d; with CONV_DTYPE set, input, weight and bias are cast to it and the output
    back to float32 (scipad_model::precision::conv2d, the Rust `run.precision = "bf16"`)."""

    def forward(self, x):
        if CONV_DTYPE is None:
            return super().forward(x)
        bias = None if self.bias is None else self.bias.to(CONV_DTYPE)
        return self._conv_forward(x.to(CONV_DTYPE), self.weight.to(CONV_DTYPE), bias).float()


# ------------------------------------------------------------------ ResNet (resnet.rs)
def conv_kxk(in_c, out_c, k, stride):
    conv = Conv2d(in_c, out_c, k, stride=stride, padding=k // 2, bias=False)
    nn.init.kaiming_normal_(conv.weight, mode="fan_out", nonlinearity="relu")
    return conv


class ResidualBlock(nn.Module):
    """torchvision BasicBlock (resnet18) or Bottleneck v1.5 (resnet50, stride on the 3x3)."""

    def __init__(self, bottleneck, in_planes, planes, stride):
        super().__init__()
        expansion = 4 if bottleneck else 1
        out_planes = planes * expansion
        self.bottleneck = bottleneck
        if bottleneck:
            self.conv1 = conv_kxk(in_planes, planes, 1, 1)
            self.conv2 = conv_kxk(planes, planes, 3, stride)
            self.conv3 = conv_kxk(planes, out_planes, 1, 1)
            self.bn3 = nn.BatchNorm2d(out_planes)
        else:
            self.conv1 = conv_kxk(in_planes, planes, 3, stride)
            self.conv2 = conv_kxk(planes, planes, 3, 1)
        self.bn1 = nn.BatchNorm2d(planes)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample = None
        if stride != 1 or in_planes != out_planes:
            self.downsample = nn.Sequential(conv_kxk(in_planes, out_planes, 1, stride), nn.BatchNorm2d(out_planes))

    def forward(self, x):
        identity = x if self.downsample is None else self.downsample(x)
        out = F.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        if self.bottleneck:
            out = self.bn3(self.conv3(F.relu(out)))
        return F.relu(out + identity)  # last_block_relu = true (default in Rust)


class ResnetEncoder(nn.Module):
    """Returns [relu(bn1(conv1)), layer1, .., layerN], like scipad_model::resnet::ResnetEncoder."""

    def __init__(self, resnet50=False, in_channels=3, base_width=64, num_layers=4):
        super().__init__()
        w = base_width
        self.conv1 = Conv2d(in_channels, w, 7, stride=2, padding=3, bias=False)
        nn.init.kaiming_normal_(self.conv1.weight, mode="fan_out", nonlinearity="relu")
        self.bn1 = nn.BatchNorm2d(w)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        blocks = [3, 4, 6, 3] if resnet50 else [2, 2, 2, 2]
        expansion = 4 if resnet50 else 1
        in_planes = w
        layers = []
        for i in range(num_layers):
            planes = w << i
            stride = 1 if i == 0 else 2
            layer = []
            for b in range(blocks[i]):
                layer.append(ResidualBlock(resnet50, in_planes, planes, stride if b == 0 else 1))
                in_planes = planes * expansion
            layers.append(nn.Sequential(*layer))
        self.layers = nn.ModuleList(layers)

    def forward(self, x):
        x = (x - INPUT_MEAN) / INPUT_STD
        stem = F.relu(self.bn1(self.conv1(x)))  # [B, w, H/2, W/2]
        x = self.maxpool(stem)  # [B, w, H/4, W/4]
        features = [stem]
        for layer in self.layers:
            x = layer(x)
            features.append(x)
        return features


# --------------------------------------------------- DepthNet (depth_net.rs, depth_decoder.rs)
class ReflectConv3x3(nn.Module):
    def __init__(self, in_c, out_c):
        super().__init__()
        self.conv = Conv2d(in_c, out_c, 3)  # bias, no padding: the pad is explicit

    def forward(self, x):
        return self.conv(F.pad(x, (1, 1, 1, 1), mode="reflect"))


class ConvBlock(nn.Module):
    def __init__(self, in_c, out_c):
        super().__init__()
        self.conv = ReflectConv3x3(in_c, out_c)

    def forward(self, x):
        return F.elu(self.conv(x), alpha=1.0)


class DepthDecoder(nn.Module):
    def __init__(self, enc=(64, 64, 128, 256, 512), dec=(16, 32, 64, 128, 256)):
        super().__init__()
        self.upconv_0 = nn.ModuleList([ConvBlock(enc[4] if i == 4 else dec[i + 1], dec[i]) for i in range(5)])
        self.upconv_1 = nn.ModuleList([ConvBlock(dec[i] + (enc[i - 1] if i > 0 else 0), dec[i]) for i in range(5)])
        self.dispconv = nn.ModuleList([ReflectConv3x3(dec[s], 1) for s in range(NUM_SCALES)])

    def forward(self, features):
        x = features[4]
        disps = [None] * NUM_SCALES
        for i in range(4, -1, -1):
            x = self.upconv_0[i](x)
            x = F.interpolate(x, scale_factor=2, mode="nearest")
            if i > 0:
                x = torch.cat([x, features[i - 1]], 1)
            x = self.upconv_1[i](x)
            if i < NUM_SCALES:
                disps[i] = torch.sigmoid(self.dispconv[i](x))
        return disps


class DepthNet(nn.Module):
    def __init__(self):
        super().__init__()
        self.encoder = ResnetEncoder(False, 3)
        self.decoder = DepthDecoder()

    def forward(self, image):
        return self.decoder(self.encoder(image))


def disp_to_depth(disp, min_depth=MIN_DEPTH, max_depth=MAX_DEPTH):
    min_disp, max_disp = 1.0 / max_depth, 1.0 / min_depth
    return 1.0 / (disp * (max_disp - min_disp) + min_disp)


# ------------------------------------------- Baseline PoseNet (pose_baseline.rs, pose_decoder.rs)
class PoseDecoder(nn.Module):
    def __init__(self, enc_c=512, hidden=256):
        super().__init__()
        self.squeeze = Conv2d(enc_c, hidden, 1)
        self.pose_0 = Conv2d(hidden, hidden, 3, padding=1)
        self.pose_1 = Conv2d(hidden, hidden, 3, padding=1)
        self.pose_2 = Conv2d(hidden, 6, 1)

    def forward(self, last):
        x = F.relu(self.squeeze(last))
        x = F.relu(self.pose_0(x))
        x = F.relu(self.pose_1(x))
        x = self.pose_2(x).mean(3).mean(2)  # [B, 6]
        x = x.reshape(-1, 1, 6) * POSE_OUTPUT_SCALE
        return x[..., :3], x[..., 3:]


class BaselinePoseNet(nn.Module):
    def __init__(self):
        super().__init__()
        self.encoder = ResnetEncoder(False, 6)
        self.decoder = PoseDecoder(512, 256)

    def forward(self, frame0, source, previous, depth0, inv_k):
        pair = torch.cat([source, frame0] if previous else [frame0, source], 1)
        axisangle, translation = self.decoder(self.encoder(pair)[-1])
        return axisangle, translation, previous


# ------------------------------------------------------ SCIPaD PoseNet (pose_scipad/*.rs)
class FrozenFeatureBranch(nn.Module):
    """ResNet-50 conv1..layer3, frozen: requires_grad False, BN always in eval mode, no graph."""

    def __init__(self):
        super().__init__()
        self.encoder = ResnetEncoder(True, 3, 64, num_layers=3)
        self.encoder.requires_grad_(False)
        self.encoder.eval()

    def train(self, mode=True):  # model.train() must not switch the frozen BN to batch stats
        super().train(False)
        return self

    def forward(self, image):
        with torch.no_grad():
            return self.encoder(image)[1:4]  # [B,256,H/4], [B,512,H/8], [B,1024,H/16]


def l2_normalize_channels(x):
    return x / x.pow(2).sum(1, keepdim=True).sqrt().clamp_min(1e-12)


def window_affinity_slices(target, reference, d):
    """caffe.rs window_affinity: d^2 shifted slices of the zero-padded reference."""
    _, _, h, w = target.shape
    r = d // 2
    padded = F.pad(reference, (r, r, r, r))
    slices = []
    for ky in range(d):
        for kx in range(d):
            slices.append((padded[:, :, ky:ky + h, kx:kx + w] * target).sum(1, keepdim=True))
    return torch.cat(slices, 1)  # [B, d*d, H, W], index ky*d + kx


def window_affinity_unfold(target, reference, d):
    """Same values via F.unfold, as the released SCIPaD code (materialises [B, C*d^2, H*W])."""
    b, c, h, w = target.shape
    unf = F.unfold(reference, d, padding=d // 2).view(b, c, d * d, h, w)
    return (unf * target.unsqueeze(2)).sum(1)


def caffe(target, reference, d, impl="slices"):
    target, reference = l2_normalize_channels(target), l2_normalize_channels(reference)
    fn = window_affinity_slices if impl == "slices" else window_affinity_unfold
    affinity = fn(target, reference, d)
    prob = torch.softmax(affinity, 1)  # temperature 1
    r = d // 2
    idx = torch.arange(d * d, device=affinity.device)
    dy = (idx // d - r).to(prob.dtype).view(1, -1, 1, 1)
    dx = (idx % d - r).to(prob.dtype).view(1, -1, 1, 1)
    flow = torch.cat([(prob * dy).sum(1, keepdim=True), (prob * dx).sum(1, keepdim=True)], 1)
    confidence = affinity.amax(1, keepdim=True) * prob.amax(1, keepdim=True)
    return flow, confidence


def backproject(depth, inv_k):
    """BackprojectDepth: [B,1,H,W], [B,4,4] -> [B,4,H*W] (x, y, z, 1)."""
    b, _, h, w = depth.shape
    ys, xs = torch.meshgrid(
        torch.arange(h, device=depth.device, dtype=depth.dtype),
        torch.arange(w, device=depth.device, dtype=depth.dtype),
        indexing="ij",
    )
    grid = torch.stack([xs.reshape(-1), ys.reshape(-1), torch.ones_like(xs).reshape(-1)], 0)  # [3, HW]
    rays = inv_k[:, :3, :3] @ grid.unsqueeze(0).expand(b, 3, h * w)
    points = depth.reshape(b, 1, h * w) * rays
    return torch.cat([points, torch.ones(b, 1, h * w, device=depth.device, dtype=depth.dtype)], 1)


def point_cloud_pyramid(depth, inv_k, sizes):
    """points.rs: detached depth, back-projected, bilinear resize align_corners=True."""
    with torch.no_grad():
        b, _, h, w = depth.shape
        pts = backproject(depth.detach().float(), inv_k.float())[:, :3].reshape(b, 3, h, w)
        return [F.interpolate(pts, size=s, mode="bilinear", align_corners=True) for s in sizes]


def min_max_normalize(x):
    b = x.shape[0]
    flat = x.reshape(b, -1)
    mn = flat.amin(1).view(b, 1, 1, 1)
    mx = flat.amax(1).view(b, 1, 1, 1)
    return (x - mn) / (mx - mn + 1e-8)


def absolute_positions(h, w, device):
    rows = torch.arange(h, device=device, dtype=torch.float32).view(h, 1).expand(h, w)
    cols = torch.arange(w, device=device, dtype=torch.float32).view(1, w).expand(h, w)
    return torch.stack([2.0 * rows / h - 1.0, 2.0 * cols / w - 1.0], 0).unsqueeze(0)  # [1,2,h,w]


class PositionEmbedding(nn.Module):
    def __init__(self, in_c, e):
        super().__init__()
        self.conv1 = Conv2d(in_c, e, 1)
        self.norm = nn.BatchNorm2d(e)
        self.conv2 = Conv2d(e, e, 1)

    def forward(self, x):
        return self.conv2(self.norm(F.relu(self.conv1(x))))


class Pca(nn.Module):
    def __init__(self, e=96):
        super().__init__()
        self.position = PositionEmbedding(2, e)  # f, shared by flow and absolute position
        self.points = PositionEmbedding(3, e)  # g

    def forward(self, flow, confidence, points):
        _, _, h, w = flow.shape
        motion = self.position(min_max_normalize(flow))
        motion = motion + self.position(absolute_positions(h, w, flow.device))  # BN sees the [1,..] map
        motion = motion * confidence
        return motion + self.points(min_max_normalize(points))


class Hpei(nn.Module):
    def __init__(self, sem=(64, 128, 256, 512), e=96):
        super().__init__()
        self.reduce = nn.ModuleList([Conv2d(e, sem[i], 1) for i in range(3)])
        self.convs = nn.ModuleList([Conv2d(sem[i], sem[i + 1], 3, padding=1) for i in range(3)])
        self.gates = nn.Parameter(torch.zeros(3))
        self.down = nn.AvgPool2d(2)

    def forward(self, semantic, positional):
        fused = None
        for i in range(3):
            pos = self.reduce[i](positional[i])
            g = self.gates[i].view(1, 1, 1, 1)
            x = pos * g + semantic[i] * (1.0 - g)
            if fused is not None:
                x = x + fused
            fused = self.down(F.relu(self.convs[i](x)))
        return semantic[3] + fused


class ScipadPoseDecoder(nn.Module):
    def __init__(self, in_c=512, squeeze=256, hidden=64):
        super().__init__()
        self.squeeze = Conv2d(in_c, squeeze, 1)
        self.fc1 = nn.Linear(squeeze, hidden)
        self.fc2 = nn.Linear(hidden, 6)

    def forward(self, x):
        x = F.relu(self.squeeze(x)).mean(3).mean(2)
        x = self.fc2(F.relu(self.fc1(x))) * POSE_OUTPUT_SCALE
        x = x.reshape(-1, 1, 6)
        return x[..., :3], x[..., 3:]


class ScipadPoseNet(nn.Module):
    WINDOWS = (9, 5, 3)

    def __init__(self, caffe_impl="slices"):
        super().__init__()
        self.semantic = ResnetEncoder(False, 6)
        self.frozen = FrozenFeatureBranch()
        self.pca = Pca(96)
        self.hpei = Hpei((64, 128, 256, 512), 96)
        self.decoder = ScipadPoseDecoder(512, 256, 64)
        self.caffe_impl = caffe_impl

    def forward(self, frame0, source, previous, depth0, inv_k):
        _, _, h, w = frame0.shape
        pair = torch.cat([source, frame0] if previous else [frame0, source], 1)
        semantic = self.semantic(pair)[1:]  # layer1..layer4
        sizes = [(h // 4, w // 4), (h // 8, w // 8), (h // 16, w // 16)]
        fq = self.frozen(frame0)  # query = frame 0 (released_backward_query off)
        fr = self.frozen(source)
        with torch.autocast(frame0.device.type, enabled=False):
            points = point_cloud_pyramid(depth0, inv_k, sizes)
        positional = []
        for i in range(3):
            with torch.no_grad():  # frozen features: CAFFE outside autograd (net.rs level_flow)
                flow, confidence = caffe(fq[i], fr[i], self.WINDOWS[i], self.caffe_impl)
            positional.append(self.pca(flow, confidence, points[i]))
        fused = self.hpei(semantic, positional)
        axisangle, translation = self.decoder(fused)
        return axisangle, translation, previous


# ------------------------------------------------------------- geometry (scipad-geometry)
def rot_from_axisangle(vec):
    angle = vec.pow(2).sum(1, keepdim=True).sqrt()  # [B, 1]
    axis = vec / (angle + 1e-7)
    ca, sa = torch.cos(angle), torch.sin(angle)
    c = 1 - ca
    x, y, z = axis[:, 0:1], axis[:, 1:2], axis[:, 2:3]
    xs, ys, zs = x * sa, y * sa, z * sa
    x_c, y_c, z_c = x * c, y * c, z * c
    xy_c, yz_c, zx_c = x * y_c, y * z_c, z * x_c
    zero, one = torch.zeros_like(ca), torch.ones_like(ca)
    m = [x * x_c + ca, xy_c - zs, zx_c + ys, zero,
         xy_c + zs, y * y_c + ca, yz_c - xs, zero,
         zx_c - ys, yz_c + xs, z * z_c + ca, zero,
         zero, zero, zero, one]
    return torch.cat(m, 1).reshape(-1, 4, 4)


def translation_matrix(t):
    zero, one = torch.zeros_like(t[:, 0:1]), torch.ones_like(t[:, 0:1])
    m = [one, zero, zero, t[:, 0:1], zero, one, zero, t[:, 1:2], zero, zero, one, t[:, 2:3], zero, zero, zero, one]
    return torch.cat(m, 1).reshape(-1, 4, 4)


def transformation_from_parameters(axisangle, translation, invert):
    r = rot_from_axisangle(axisangle)
    if invert:
        return r.transpose(1, 2) @ translation_matrix(-translation)
    return translation_matrix(translation) @ r


def project(points, k, t, h, w):
    b = points.shape[0]
    p = (k @ t)[:, :3, :]
    cam = p @ points  # [B, 3, HW]
    pix = cam[:, :2] / (cam[:, 2:3] + 1e-7)
    pix = pix.reshape(b, 2, h, w).permute(0, 2, 3, 1)  # [B, H, W, 2]
    scale = torch.tensor([1.0 / (w - 1), 1.0 / (h - 1)], device=pix.device, dtype=pix.dtype)
    return (pix * scale - 0.5) * 2.0


def reproject(source, depth, inv_k, k, t):
    _, _, h, w = depth.shape
    pix = project(backproject(depth, inv_k), k, t, h, w)
    return F.grid_sample(source, pix, mode="bilinear", padding_mode="border", align_corners=True)


# ------------------------------------------------------------ objective (scipad-objective)
def ssim_loss(x, y):
    x = F.pad(x, (1, 1, 1, 1), mode="reflect")
    y = F.pad(y, (1, 1, 1, 1), mode="reflect")
    pool = lambda t: F.avg_pool2d(t, 3, 1)  # noqa: E731
    mu_x, mu_y = pool(x), pool(y)
    sigma_x = pool(x * x) - mu_x * mu_x
    sigma_y = pool(y * y) - mu_y * mu_y
    sigma_xy = pool(x * y) - mu_x * mu_y
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    n = (2 * mu_x * mu_y + c1) * (2 * sigma_xy + c2)
    d = (mu_x * mu_x + mu_y * mu_y + c1) * (sigma_x + sigma_y + c2)
    return ((1 - n / d) / 2).clamp(0, 1)


def reprojection_error(pred, target):
    l1 = (target - pred).abs().mean(1, keepdim=True)
    return 0.85 * ssim_loss(pred, target).mean(1, keepdim=True) + 0.15 * l1


def smoothness(disp, image):
    disp = disp / (disp.mean(2, keepdim=True).mean(3, keepdim=True) + 1e-7)
    gdx = (disp[..., :-1] - disp[..., 1:]).abs()
    gdy = (disp[..., :-1, :] - disp[..., 1:, :]).abs()
    gix = (image[..., :-1] - image[..., 1:]).abs().mean(1, keepdim=True)
    giy = (image[..., :-1, :] - image[..., 1:, :]).abs().mean(1, keepdim=True)
    return (gdx * torch.exp(-gix)).mean() + (gdy * torch.exp(-giy)).mean()


def monodepth_loss(target, sources, disps, k, inv_k, transforms):
    _, _, h, w = target.shape
    identity = torch.cat([reprojection_error(s, target) for s in sources], 1)  # once, all scales
    per_scale, photo, smooth, masked = [], [], [], []
    for scale, disp in enumerate(disps):
        hs, ws = disp.shape[-2:]
        disp_full = disp if (hs, ws) == (h, w) else F.interpolate(disp, size=(h, w), mode="bilinear", align_corners=False)
        depth = disp_to_depth(disp_full)
        warped = torch.cat(
            [reprojection_error(reproject(s, depth, inv_k, k, t), target) for s, t in zip(sources, transforms)], 1
        )
        noisy = identity + torch.randn_like(identity) * 1e-5
        combined = torch.cat([noisy, warped], 1)
        ph = combined.amin(1, keepdim=True).mean()
        masked.append((combined.detach().argmin(1) < identity.shape[1]).float().mean())
        image = target if (hs, ws) == (h, w) else F.interpolate(target, size=(hs, ws), mode="bilinear", align_corners=False)
        sm = smoothness(disp, image) * (1e-3 / 2 ** scale)
        per_scale.append(ph + sm)
        photo.append(ph)
        smooth.append(sm)
    mean = lambda t: torch.stack(t).mean()  # noqa: E731
    return mean(per_scale), mean(photo), mean(smooth), mean(masked).detach()


# --------------------------------------------------------------------- the step (step.rs)
class ScipadModel(nn.Module):
    def __init__(self, pose, caffe_impl="slices"):
        super().__init__()
        self.depth = DepthNet()
        self.pose = ScipadPoseNet(caffe_impl) if pose == "scipad" else BaselinePoseNet()


def forward_loss(model, frames_aug, frames, k, inv_k, amp_dtype):
    """frames[0] = frame 0, frames[1] = frame -1, frames[2] = frame +1 (offsets [0, -1, 1])."""
    dev = frames[0].device.type
    with torch.autocast(dev, dtype=amp_dtype or torch.bfloat16, enabled=amp_dtype is not None):
        disps = model.depth(frames_aug[0])
    disps = [d.float() for d in disps]
    depth0 = disp_to_depth(disps[0])
    b = k.shape[0]
    transforms = []
    for i, offset in ((1, -1), (2, 1)):
        with torch.autocast(dev, dtype=amp_dtype or torch.bfloat16, enabled=amp_dtype is not None):
            axisangle, translation, invert = model.pose(frames_aug[0], frames_aug[i], offset < 0, depth0, inv_k)
        transforms.append(
            transformation_from_parameters(axisangle.float().reshape(b, 3), translation.float().reshape(b, 3), invert)
        )
    return monodepth_loss(frames[0], [frames[1], frames[2]], disps, k, inv_k, transforms)


def synthetic_batch(b, h, w, seed=0):
    """train_step.rs synthetic_batch: smooth pattern + 0.1 noise, shifts 0, -2, +2; KITTI K."""
    g = torch.Generator().manual_seed(seed)
    ys = torch.arange(h, dtype=torch.float32).view(h, 1)
    frames = []
    for shift in (0.0, -2.0, 2.0):
        xs = torch.arange(w, dtype=torch.float32).view(1, w) + shift
        pattern = 0.5 + 0.3 * torch.sin(xs * 0.07) * torch.cos(ys * 0.05)  # [h, w]
        noise = torch.rand(b, 3, h, w, generator=g)
        frames.append((pattern + 0.1 * noise).clamp(0.0, 1.0))
    fx, fy, cx, cy = 0.58 * w, 1.92 * h, 0.5 * w, 0.5 * h
    k = torch.tensor([[fx, 0, cx, 0], [0, fy, cy, 0], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=torch.float32)
    inv_k = torch.linalg.inv(k)
    return frames, k.expand(b, 4, 4).contiguous(), inv_k.expand(b, 4, 4).contiguous()


def count_params(module):
    trainable = sum(p.numel() for p in module.parameters() if p.requires_grad)
    frozen = sum(p.numel() for p in module.parameters() if not p.requires_grad)
    return {"trainable": trainable, "frozen": frozen}


def all_param_counts():
    with torch.device("meta"):
        return {
            "depth": count_params(DepthNet()),
            "pose_scipad": count_params(ScipadPoseNet()),
            "pose_baseline": count_params(BaselinePoseNet()),
        }


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pose", choices=["scipad", "baseline"], default="scipad")
    ap.add_argument("--height", type=int, default=192)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--device", choices=["cuda", "cpu"], default="cuda")
    ap.add_argument("--compile", choices=["none", "default", "reduce-overhead", "max-autotune"], default="none")
    ap.add_argument("--channels-last", action="store_true")
    ap.add_argument("--tf32", choices=["on", "off"], default="off")
    ap.add_argument("--dtype", choices=["fp32", "bf16", "bf16-conv"], default="fp32",
                    help="bf16: torch.autocast around the networks, geometry and loss in fp32; "
                         "bf16-conv: only the convolutions in bf16, float32 in and out (as Rust's "
                         "run.precision = \"bf16\")")
    ap.add_argument("--caffe", choices=["slices", "unfold"], default="slices",
                    help="CAFFE affinity: d^2 shifted slices as the Rust code (default), or F.unfold as the released code")
    ap.add_argument("--preload", action="store_true",
                    help="keep the batch on the device (Rust uploads it inside every step; default: upload)")
    ap.add_argument("--lr", type=float, default=1e-4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--check-learning", action="store_true",
                    help="print every loss and check that the loss decreases over the run")
    ap.add_argument("--json")
    args = ap.parse_args()
    if args.height % 32 or args.width % 32 or args.height < 64 or args.width < 64:
        sys.exit("height and width must be multiples of 32 and at least 64 (as the Rust networks require)")
    if args.device == "cuda" and not torch.cuda.is_available():
        sys.exit("--device cuda: no CUDA device visible to torch")

    device = torch.device(args.device)
    tf32 = args.tf32 == "on"
    torch.backends.cuda.matmul.allow_tf32 = tf32
    torch.backends.cudnn.allow_tf32 = tf32  # PyTorch's default is True: set it explicitly
    torch.set_float32_matmul_precision("high" if tf32 else "highest")
    if device.type == "cuda":
        torch.backends.cudnn.benchmark = True
    torch.manual_seed(args.seed)
    amp_dtype = torch.bfloat16 if args.dtype == "bf16" else None
    global CONV_DTYPE
    CONV_DTYPE = torch.bfloat16 if args.dtype == "bf16-conv" else None

    counts = all_param_counts()
    counts_match = counts == RUST_PARAM_COUNTS
    for name, c in counts.items():
        ref = RUST_PARAM_COUNTS[name]
        print(f"params {name:14s}: {c['trainable']:>11,} trainable, {c['frozen']:>10,} frozen"
              f"  (Rust: {ref['trainable']:,} / {ref['frozen']:,}){'' if c == ref else '  MISMATCH'}")

    model = ScipadModel(args.pose, args.caffe).to(device)
    memory_format = torch.channels_last if args.channels_last else torch.contiguous_format
    if args.channels_last:
        model = model.to(memory_format=torch.channels_last)
    model.train()  # batch statistics everywhere; FrozenFeatureBranch stays in eval mode
    params = [p for p in model.parameters() if p.requires_grad]
    optim = torch.optim.Adam(params, lr=args.lr, betas=(0.9, 0.999), eps=1e-8, weight_decay=0.0)

    host_frames, host_k, host_inv_k = synthetic_batch(args.batch, args.height, args.width, args.seed)
    host_frames = [f.contiguous(memory_format=memory_format) for f in host_frames]

    def upload():
        # Rust's HostBatch::to_device uploads frames and frames_aug (equal here) separately.
        frames = [f.to(device) for f in host_frames]
        frames_aug = [f.to(device) for f in host_frames]
        return frames_aug, frames, host_k.to(device), host_inv_k.to(device)

    preloaded = upload() if args.preload else None

    step_fn = forward_loss
    if args.compile != "none":
        step_fn = torch.compile(forward_loss, mode=None if args.compile == "default" else args.compile)

    def sync():
        if device.type == "cuda":
            torch.cuda.synchronize()

    if device.type == "cuda":
        device_name = torch.cuda.get_device_name(device)
    else:
        device_name = f"cpu ({platform.processor() or platform.machine()}, {torch.get_num_threads()} threads)"
    out = {
        "impl": "pytorch",
        "versions": {"python": sys.version.split()[0], "torch": torch.__version__,
                     "cuda": torch.version.cuda, "cudnn": torch.backends.cudnn.version()},
        "device": device_name,
        "args": vars(args),
        "compile": args.compile,
        "tf32": {"matmul": torch.backends.cuda.matmul.allow_tf32, "cudnn": torch.backends.cudnn.allow_tf32},
        "cudnn_benchmark": torch.backends.cudnn.benchmark,
        "optimizer": {"name": "Adam", "lr": args.lr, "betas": [0.9, 0.999], "eps": 1e-8, "weight_decay": 0.0,
                      "implementation": "torch.optim.Adam default (foreach on CUDA)"},
        "batch_upload_in_step": not args.preload,
        "param_counts": counts,
        "rust_param_counts": RUST_PARAM_COUNTS,
        "param_counts_match": counts_match,
        "status": "running",
        "steps_done": 0,
        "step_ms": [],
        "losses": [],
    }

    def summarise():
        timed = out["step_ms"][args.warmup:]
        if timed:
            s = sorted(timed)
            median = s[len(s) // 2]
            out["timed_steps"] = len(timed)
            out["median_ms"] = median
            out["mean_ms"] = sum(timed) / len(timed)
            out["images_per_s"] = args.batch / (median / 1e3)
        if device.type == "cuda":
            out["peak_mem_allocated_mib"] = torch.cuda.max_memory_allocated(device) / 2 ** 20
            out["peak_mem_reserved_mib"] = torch.cuda.max_memory_reserved(device) / 2 ** 20
        if out["losses"]:
            out["last_loss"] = out["losses"][-1]

    def write():
        if args.json:
            tmp = args.json + ".tmp"
            with open(tmp, "w") as f:
                json.dump(out, f, indent=1)
            os.replace(tmp, args.json)

    write()
    try:
        for i in range(args.warmup + args.steps):
            t0 = time.perf_counter()
            frames_aug, frames, k, inv_k = preloaded if preloaded else upload()
            total, photo, smooth, masked = step_fn(model, frames_aug, frames, k, inv_k, amp_dtype)
            metrics = torch.stack([total.detach(), photo.detach(), smooth.detach(), masked]).cpu().tolist()
            if not math.isfinite(metrics[0]):
                raise FloatingPointError(f"non-finite loss at step {i}: {metrics}")
            optim.zero_grad(set_to_none=True)
            total.backward()
            optim.step()
            sync()
            dt = (time.perf_counter() - t0) * 1e3
            out["step_ms"].append(dt)
            out["losses"].append(metrics[0])
            out["steps_done"] = i + 1
            print(f"step {i}: {dt:.1f} ms, loss {metrics[0]:.5f} (photometric {metrics[1]:.5f}, "
                  f"smoothness {metrics[2]:.6f}, automasked {metrics[3]:.3f})"
                  f"{' (warm-up)' if i < args.warmup else ''}", file=sys.stderr, flush=True)
            summarise()
            write()
    except Exception as e:  # noqa: BLE001
        out["status"] = "failed"
        key = "compile_error" if args.compile != "none" else "error"
        out[key] = f"{type(e).__name__}: {e}"[:4000]
        out["traceback_tail"] = traceback.format_exc()[-4000:]
        summarise()
        write()
        print(f"{key}: {out[key][:1000]}", file=sys.stderr)
        sys.exit(0 if args.compile != "none" else 1)

    out["status"] = "ok"
    if args.check_learning:
        n = max(1, len(out["losses"]) // 4)
        first = sum(out["losses"][:n]) / n
        last = sum(out["losses"][-n:]) / n
        out["learning_check"] = {"first_mean": first, "last_mean": last, "decreased": last < first}
        print(f"learning check: mean loss of the first {n} steps {first:.5f}, of the last {n} {last:.5f}: "
              f"{'decreases' if last < first else 'DOES NOT decrease'}")
    summarise()
    write()
    print(json.dumps({k: out.get(k) for k in ("device", "compile", "median_ms", "mean_ms", "images_per_s",
                                               "peak_mem_allocated_mib", "peak_mem_reserved_mib", "last_loss",
                                               "param_counts_match")}))
    if args.json:
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
