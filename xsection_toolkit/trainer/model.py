"""The X-Section network: input blend -> ResNet encoder -> 5 upsampling blocks -> thickness.

Paper, "Thickness Network Architecture": a first convolution blends the stacked input (depth + silhouette, or RGB +
depth) into the 3-channel image an ImageNet ResNet expects; the ResNet without its pooling and classifier reduces a
crop (``dataset_spec.crop.CROP_SIZE``, 4:3) 32x to a 3x4 code (2048 channels for ResNet-50/101, 512 for ResNet-18/34); five blocks of
``bilinear upsample x2 -> conv3x3 -> conv3x3`` with ReLU bring it back to the crop size; the very last convolution is
linear. There are no skip connections between encoder and decoder.

Options beside the paper's network (defaults keep it exactly):

- ``decoder="unet"``: encoder-decoder skip connections, U-Net style. Each upsampling block concatenates the
  encoder feature map of its output resolution (layer3, layer2, layer1, the stem's stride-2 map, and the blended
  full-resolution input) before its first convolution, so detail finer than the 3x4 code reaches the output.
  The encoder is the same module list, so ``--pretrained`` weights load into either decoder.
- ``uncertainty="laplace" | "gaussian"``: the last convolution has a second output channel, the per-pixel log
  scale ``s`` (Laplace: ``b = exp(s)``; Gaussian: ``sigma = exp(s)``), trained with the negative log-likelihood
  (``metrics.nll_loss``). :meth:`XSectionNet.predict` returns the thickness and its standard deviation in metres
  (Laplace: ``sqrt(2) b``), ``forward`` the thickness alone.
- ``crop_gain=True``: one gain per crop. A linear layer on the code's global average predicts a log gain ``g``
  and the decoder's thickness is multiplied by ``exp(g)`` (the log scale of an uncertainty head gains ``g``).
  Most of a short run's error is one factor per crop (the object's overall thickness: a thin-walled bowl against a
  solid can), which a U-Net decoder otherwise has to carry from the 3x4 code through five blocks of local
  convolutions; the gain gives it one direct path. It starts at 0 (gain 1), so the network begins as without it.
- ``scale_input=True`` (``"+scale"`` layouts only): the image network sees the crop's pixel size too, as a
  constant channel of ``log(mm per crop pixel)``. The scale-free layouts hide an object's metric size from the
  network (a crop shows its shape in crop pixels), and size is what tells apart objects of one shape: a sugar box
  from a cracker box, a foam brick from a can. The output is still converted to metres by the same pixel size.
- ``object_classes=K``: an auxiliary head for training only, a linear layer on the code's global average giving
  (N, K) logits of which training object a crop shows (:meth:`XSectionNet.forward_train`). Its cross-entropy beside
  the thickness loss (``TrainConfig.object_loss``) teaches the encoder to tell the objects apart, which is what
  sets a crop's overall thickness; prediction never uses it.

The paper does not give the decoder widths. The default halves the channels from ``width / 4`` each block
(ResNet-50: 512, 256, 128, 64, 32): starting at the full 2048 would make the decoder ~7 GFLOP per crop, seven times
the encoder, for no stated reason. Pass ``decoder_channels`` to change it.
"""

from __future__ import annotations

import math
import os
import warnings
from pathlib import Path

import torch
from torch import nn
from torch.nn import functional as F

from xsection_toolkit.dataset_spec.crop import network_padding
from xsection_toolkit.trainer.preprocess import SCALE_UNIT_PX, base_inputs, is_scaled, num_channels

BACKBONES = {"resnet18": 512, "resnet34": 512, "resnet50": 2048, "resnet101": 2048}
_WEIGHTS = {"resnet18": "ResNet18_Weights", "resnet34": "ResNet34_Weights",
            "resnet50": "ResNet50_Weights", "resnet101": "ResNet101_Weights"}


def default_decoder_channels(width: int) -> tuple[int, ...]:
    """Five decoder widths, halving from ``width / 4`` (2048 -> 512..32, 512 -> 128..8 floored at 16)."""
    return tuple(max(width // 4 >> i, 16) for i in range(5))


DECODERS = ("plain", "unet")
MAX_OBJECT_CLASSES = 100_000  # object_classes bound: a checkpoint's value is checked before the head is allocated
UNCERTAINTY = (None, "laplace", "gaussian")
# Channels of the encoder maps a U-Net decoder block concatenates, by output resolution (stride 16, 8, 4, 2, 1):
# layer3, layer2, layer1, the stem (conv1-bn-relu) and the 3-channel blended input.
SKIP_CHANNELS = {"resnet18": (256, 128, 64, 64, 3), "resnet34": (256, 128, 64, 64, 3),
                 "resnet50": (1024, 512, 256, 64, 3), "resnet101": (1024, 512, 256, 64, 3)}


class UpBlock(nn.Module):
    """Bilinear upsample x2 [-> concat skip] -> conv3x3 -> ReLU -> conv3x3 -> ReLU (last ReLU dropped if
    ``linear_out``); ``c_skip`` > 0 adds the skip map's channels to the first convolution's input."""

    def __init__(self, c_in: int, c_out: int, c_last: int | None = None, linear_out: bool = False, c_skip: int = 0):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in + c_skip, c_out, 3, padding=1)
        self.conv2 = nn.Conv2d(c_out, c_last or c_out, 3, padding=1)
        self.linear_out = linear_out

    def forward(self, x: torch.Tensor, skip: torch.Tensor | None = None) -> torch.Tensor:
        """Upsample ``x`` by 2, concatenate ``skip`` if given, and convolve."""
        x = F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=False)
        if skip is not None:
            x = torch.cat([x, skip], dim=1)
        x = F.relu(self.conv1(x), inplace=True)
        x = self.conv2(x)
        return x if self.linear_out else F.relu(x, inplace=True)


def _cached_imagenet_file(backbone: str) -> Path | None:
    """The torchvision ImageNet weights file for ``backbone`` if it is already in the torch hub cache."""
    import torchvision.models as tvm

    enum = getattr(tvm, _WEIGHTS[backbone])
    hub = Path(torch.hub.get_dir()) / "checkpoints"
    for member in ("IMAGENET1K_V1", "IMAGENET1K_V2"):
        if hasattr(enum, member):
            path = hub / os.path.basename(getattr(enum, member).url)
            if path.is_file():
                return path
    return None


def _load_encoder_weights(resnet: nn.Module, backbone: str, pretrained: str | os.PathLike | None) -> str:
    """Load ImageNet weights into ``resnet`` without ever downloading; return where they came from."""
    if pretrained is None or str(pretrained).lower() in ("none", "random", ""):
        return "random"
    path = _cached_imagenet_file(backbone) if str(pretrained) == "imagenet" else Path(pretrained)
    if path is None or not path.is_file():
        what = f"no {backbone} ImageNet weights in {torch.hub.get_dir()}/checkpoints" if str(pretrained) == "imagenet" \
            else f"pretrained weights file {pretrained} not found"
        warnings.warn(f"XSectionNet: {what}; the encoder starts from random initialisation "
                      f"(weights are never downloaded; put a torchvision .pth there or pass a file path)", stacklevel=3)
        return "random"
    state = torch.load(path, map_location="cpu", weights_only=True)
    if isinstance(state, dict) and "state_dict" in state:
        state = state["state_dict"]
    state = {k: v for k, v in state.items() if not k.startswith("fc.")}
    missing, unexpected = resnet.load_state_dict(state, strict=False)
    missing = [k for k in missing if not k.startswith("fc.")]  # the classifier is dropped anyway
    if missing or unexpected:
        raise ValueError(f"{path}: not a torchvision {backbone} state dict "
                         f"(missing {sorted(missing)[:4]}, unexpected {sorted(unexpected)[:4]})")
    return str(path)


class XSectionNet(nn.Module):
    """Cross-sectional thickness from one object crop.

    Parameters
    ----------
    backbone : ``"resnet18" | "resnet34" | "resnet50" | "resnet101"``
    inputs : ``"ds"`` (depth + silhouette, 2 channels) or ``"rgbd"`` (RGB + depth, 4 channels), or their
        scale-free ``"+scale"`` layouts (``xsection_toolkit.trainer.preprocess``): the last channel (the crop's
        pixel size, mm) bypasses the network, which predicts thickness (and log scale) in crop pixels; the outputs
        are converted to metres with it
    pretrained : None or ``"none"`` (random), ``"imagenet"`` (torchvision weights, only if already in the torch hub cache), or a
        path to a torchvision ResNet state dict; random initialisation with a warning when not available
    decoder_channels : five decoder widths; default :func:`default_decoder_channels`
    decoder : ``"plain"`` (the paper's, no skips) or ``"unet"`` (encoder-decoder skip connections)
    uncertainty : None, ``"laplace"`` or ``"gaussian"``: add the per-pixel log-scale output channel
    crop_gain : one learnt gain per crop from the code's global average (see the module docstring)
    scale_input : the ``"+scale"`` layouts' pixel size as an input channel too (see the module docstring)
    object_classes : K > 0 adds the object head, (N, K) logits from the code's global average
        (:meth:`forward_train`; training only); at most ``MAX_OBJECT_CLASSES``

    ``forward``: (N, C, H, W) float32 -> (N, 1, H, W) float32 thickness in metres, any H and W (the crop size
    ``CROP_SIZE`` by default; the code is (N, width, H/32, W/32)); sides that are not multiples of 32 are padded
    with edge values up to the next ones (``dataset_spec.crop.network_padding``) and the output cut back. ``forward_all`` also returns the log scale
    (N, 1, H, W) (None without an uncertainty head); ``predict`` the thickness and its std in metres.
    """

    def __init__(self, backbone: str = "resnet50", inputs: str = "ds", pretrained: str | os.PathLike | None = None,
                 decoder_channels: tuple[int, ...] | None = None, decoder: str = "plain",
                 uncertainty: str | None = None, crop_gain: bool = False, object_classes: int = 0,
                 scale_input: bool = False):
        super().__init__()
        import torchvision.models as tvm

        if backbone not in BACKBONES:
            raise ValueError(f"backbone must be one of {sorted(BACKBONES)}, got {backbone!r}")
        if decoder not in DECODERS:
            raise ValueError(f"decoder must be one of {DECODERS}, got {decoder!r}")
        if uncertainty not in UNCERTAINTY:
            raise ValueError(f"uncertainty must be one of {UNCERTAINTY}, got {uncertainty!r}")
        if (isinstance(object_classes, bool) or not isinstance(object_classes, int)
                or not 0 <= object_classes <= MAX_OBJECT_CLASSES):
            raise ValueError(f"object_classes must be an integer in 0..{MAX_OBJECT_CLASSES}, got {object_classes!r}")
        self.backbone, self.inputs = backbone, inputs
        self.object_classes = object_classes
        self.decoder_kind, self.uncertainty, self.crop_gain = decoder, uncertainty, bool(crop_gain)
        self.width = BACKBONES[backbone]
        self.decoder_channels = tuple(decoder_channels or default_decoder_channels(self.width))
        if len(self.decoder_channels) != 5:
            raise ValueError(f"decoder_channels needs 5 widths, got {self.decoder_channels}")

        self.scaled = is_scaled(inputs)
        if scale_input and not self.scaled:
            raise ValueError(f"scale_input needs a '+scale' layout of inputs, got {inputs!r}")
        self.scale_input = bool(scale_input)
        self.blend = nn.Conv2d(num_channels(base_inputs(inputs)) + self.scale_input, 3, 3, padding=1)
        resnet = getattr(tvm, backbone)(weights=None)
        self.weights_source = _load_encoder_weights(resnet, backbone, pretrained)
        self.encoder = nn.Sequential(resnet.conv1, resnet.bn1, resnet.relu, resnet.maxpool,
                                     resnet.layer1, resnet.layer2, resnet.layer3, resnet.layer4)
        chans = (self.width, *self.decoder_channels)
        skips = SKIP_CHANNELS[backbone] if decoder == "unet" else (0,) * 5
        blocks = [UpBlock(chans[i], chans[i + 1], c_skip=skips[i]) for i in range(4)]
        blocks.append(UpBlock(chans[4], chans[5], c_last=2 if uncertainty else 1, linear_out=True, c_skip=skips[4]))
        self.decoder = nn.Sequential(*blocks)
        if self.crop_gain:
            self.gain = nn.Linear(self.width, 1)
            nn.init.zeros_(self.gain.weight)
            nn.init.zeros_(self.gain.bias)
        if object_classes:
            self.object_head = nn.Linear(self.width, object_classes)
        if uncertainty:
            # Start the log scale near a few millimetres, the order of the thickness errors, so the first steps
            # of the likelihood neither ignore nor explode on the residuals.
            with torch.no_grad():
                # Scale-free outputs are in SCALE_UNIT_PX crop pixels (a few mm each at the default crops).
                self.decoder[-1].conv2.bias[1] = math.log(0.3 if self.scaled else 0.01)

    def config(self) -> dict:
        """Constructor arguments that rebuild this architecture (weights aside)."""
        out = {"backbone": self.backbone, "inputs": self.inputs, "decoder_channels": list(self.decoder_channels)}
        # Only non-default options are recorded, so checkpoints of the paper's network read as before.
        if self.decoder_kind != "plain":
            out["decoder"] = self.decoder_kind
        if self.uncertainty:
            out["uncertainty"] = self.uncertainty
        if self.crop_gain:
            out["crop_gain"] = True
        if self.object_classes:
            out["object_classes"] = self.object_classes
        if self.scale_input:
            out["scale_input"] = True
        return out

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """(N, C, H, W) -> (N, width, H/32, W/32) code."""
        return self.encoder(self.blend(x))

    def forward_all(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(thickness (N, 1, H, W) m, log scale (N, 1, H, W) or None without an uncertainty head)."""
        t, log_scale, _ = self._forward(x)
        return t, log_scale

    def forward_train(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        """:meth:`forward_all` and the object logits (N, object_classes) float32, None without an object head."""
        t, log_scale, pooled = self._forward(x)
        logits = self.object_head(pooled) if self.object_classes else None
        return t, log_scale, logits

    def _forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor]:
        """(thickness m, log scale or None, the code's global average (N, width) over the padded crop)."""
        left, right, top, bottom = network_padding((x.shape[-1], x.shape[-2]))
        if left or right or top or bottom:
            # Edge values, not zeros: a zero border would read as a hole ring around the crop. The output is
            # cut back to the crop, so training and prediction see the same network on every crop size.
            h, w = x.shape[-2:]
            t, log_scale, pooled = self._forward(F.pad(x, (left, right, top, bottom), mode="replicate"))
            cut = (..., slice(top, top + h), slice(left, left + w))
            return t[cut], None if log_scale is None else log_scale[cut], pooled
        if self.scaled:
            metres_per_unit = x[:, -1:, :1, :1] * (SCALE_UNIT_PX / 1000.0)  # (N, 1, 1, 1), from mm per pixel
            # The pixel size is positive where a crop has depth; the floor keeps the log finite on one without.
            image = (torch.cat([x[:, :-1], torch.log(x[:, -1:].clamp_min(1e-3))], dim=1) if self.scale_input
                     else x[:, :-1])
            t, log_scale, pooled = self._forward_image(image)
            return (t * metres_per_unit, None if log_scale is None else log_scale + torch.log(metres_per_unit),
                    pooled)
        return self._forward_image(x)

    def _forward_image(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor]:
        if self.decoder_kind == "plain":
            code = self.encode(x)
            y = self.decoder(code)
        else:
            h = self.blend(x)
            feats = [h]
            for i, layer in enumerate(self.encoder):
                h = layer(h)
                if i in (2, 4, 5, 6):  # after the stem's ReLU, layer1, layer2, layer3
                    feats.append(h)
            code = y = h
            for block, skip in zip(self.decoder, reversed(feats)):
                y = block(y, skip)
        t, log_scale = (y[:, :1], y[:, 1:2]) if self.uncertainty else (y, None)
        pooled = code.mean(dim=(2, 3))  # (N, width): what the crop gain and the object head read
        if self.crop_gain:
            g = self.gain(pooled)[:, :, None, None].clamp(-10.0, 10.0)  # (N, 1, 1, 1) log gain
            t = t * torch.exp(g)
            log_scale = None if log_scale is None else log_scale + g
        return t, log_scale, pooled

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Thickness (B, 1, H, W) of a batch (the scale head, if any, is in :meth:`forward_all`)."""
        return self.forward_all(x)[0]

    def predict(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(thickness (N, 1, H, W) m clamped at 0, std (N, 1, H, W) m or None without an uncertainty head)."""
        t, s = self.forward_all(x)
        return t.clamp_min(0), None if s is None else sigma_from_log_scale(s, self.uncertainty)


def sigma_from_log_scale(log_scale: torch.Tensor, family: str) -> torch.Tensor:
    """Standard deviation (m) of the predicted distribution: Gaussian ``exp(s)``, Laplace ``sqrt(2) exp(s)``."""
    s = log_scale.float().clamp(-20.0, 5.0)
    return torch.exp(s) * (math.sqrt(2.0) if family == "laplace" else 1.0)
