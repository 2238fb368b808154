"""The Q-network of paper §III-B (docs/design.md §2.1): its first weights and resets, its
weights as wire arrays, its greedy actions and its ONNX export (several flying as one:
`common.ensemble`).

Input: the 4-frame depth stack (B, 4, 80, 80), float in [0, 1] or the env's raw uint8.
Three blocks conv (stride 2, TF "same" padding) -> ReLU -> max-pool (kernel 2, "same" padding);
the paper's printed strides do not give its 1600 flat features, so we pick pool strides
2, 1, 1: 80 -conv-> 40 -pool-> 20 -conv-> 10 -pool-> 10 -conv-> 5 -pool-> 5; 5 * 5 * 64 = 1600.
Then FC 512 -> ReLU -> FC 13 (one Q-value per action of `common.spec.ACTIONS`). With
`dueling`, a dueling head (Wang et al. 2016) on the same 512 features: FC 13 gives the
advantages A and a second FC 1 the state value V, and Q = V + A - mean(A). With
`flight_state`, the first FC layer also takes the 3 values of `common.spec.FLIGHT_STATE`
(metres, divided by `FLIGHT_STATE_SCALE_M`) beside the 1600 features: 1603 inputs. With
`layer_norm`, the first FC layer's 512 outputs are layer-normalised (Ba et al. 2016, with its
learned gain and bias) before their ReLU, as value-based RL does to steady its TD learning.

PyTorch's `padding="same"` refuses stride 2, so padding is explicit and TF-style: the output
size is ceil(n / stride) and an odd total pad puts the extra pixel on the right/bottom.
"""

from __future__ import annotations

import contextlib
import io
import logging
import math
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from common.spec import (
    FLIGHT_STATE,
    FLIGHT_STATE_SCALE_M,
    NUM_ACTIONS,
    OBS_SHAPE,
    STACK,
    check_weight_init,
)

if TYPE_CHECKING:
    from common.config import TrainConfig
    from common.ensemble import QEnsemble

#: Flattened size after the three conv/pool blocks (paper §III-B: "1600 nodes").
FLAT_FEATURES = 1600


def same_padding(size: int, kernel: int, stride: int) -> tuple[int, int]:
    """(before, after) padding of TF "SAME": output ceil(size / stride), extra pad after."""
    out = math.ceil(size / stride)
    total = max((out - 1) * stride + kernel - size, 0)
    return total // 2, total - total // 2


def pad_same(x: torch.Tensor, kernel: int, stride: int, value: float = 0.0) -> torch.Tensor:
    """Pad the last two dims of `x` (N, C, H, W) so a `kernel`/`stride` op gives TF "SAME"."""
    top, bottom = same_padding(x.shape[-2], kernel, stride)
    left, right = same_padding(x.shape[-1], kernel, stride)
    if top == bottom == left == right == 0:
        return x
    return F.pad(x, (left, right, top, bottom), value=value)


class QNetwork(nn.Module):
    """Depth-stack -> 13 Q-values (paper §III-B). 904,365 parameters; 904,878 with the
    dueling head (its `value` layer, 513 more); 1,536 more with the flight state; 1,024 more
    with the layer norm (its `norm` gain and bias)."""

    #: (conv kernel, conv stride, pool stride) per block; pool kernel is always 2.
    BLOCKS = ((8, 2, 2), (4, 2, 1), (3, 2, 1))
    POOL_KERNEL = 2

    def __init__(self, num_actions: int = NUM_ACTIONS, dueling: bool = False,
                 flight_state: bool = False, layer_norm: bool = False) -> None:
        super().__init__()
        self.flight_state = flight_state
        self.conv1 = nn.Conv2d(STACK, 32, kernel_size=8, stride=2)
        self.conv2 = nn.Conv2d(32, 64, kernel_size=4, stride=2)
        self.conv3 = nn.Conv2d(64, 64, kernel_size=3, stride=2)
        self.fc1 = nn.Linear(FLAT_FEATURES + len(FLIGHT_STATE) * flight_state, 512)
        self.register_buffer("state_scale", torch.tensor(FLIGHT_STATE_SCALE_M), persistent=False)
        self.norm = nn.LayerNorm(512) if layer_norm else None
        self.fc2 = nn.Linear(512, num_actions)
        self.value = nn.Linear(512, 1) if dueling else None
        # NHWC convolutions and pools are ~1.6x faster on CPU (oneDNN) than NCHW ones here;
        # the flatten below is in NCHW order all the same (`torch.flatten` follows the logical
        # layout), so the 1600 features and the weights mean exactly what the paper's do.
        self.to(memory_format=torch.channels_last)

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """The flattened conv/pool output, (B, 1600); uint8 input is scaled by 1/255.

        Two exact rewrites make it cheaper (about a fifth of an update, docs/design.md §2.3):
        the 1/255 scale of uint8 input goes into conv1's weights (a conv is linear; the
        pixels 0..255 are exact in bfloat16 and float16, so under autocast they go there in
        one pass), and each ReLU comes after its max-pool (ReLU is monotonic, so the two
        commute), on the pooled, smaller tensor.
        """
        weight1 = self.conv1.weight
        if x.dtype == torch.uint8:
            device = x.device.type
            dtype = (torch.get_autocast_dtype(device) if torch.is_autocast_enabled(device)
                     else weight1.dtype)
            x, weight1 = x.to(dtype), weight1 * (1.0 / 255.0)
        else:
            x = x.to(weight1.dtype)
        x = x.contiguous(memory_format=torch.channels_last)
        for conv, weight, (kernel, stride, pool_stride) in zip(
            (self.conv1, self.conv2, self.conv3), (weight1, self.conv2.weight, self.conv3.weight),
            self.BLOCKS, strict=True
        ):
            (top, bottom), (left, right) = (same_padding(x.shape[-2], kernel, stride),
                                            same_padding(x.shape[-1], kernel, stride))
            if top == bottom and left == right:  # the convolution pads: no padded copy
                x = F.conv2d(x, weight, conv.bias, stride, (top, left))
            else:
                x = F.conv2d(pad_same(x, kernel, stride), weight, conv.bias, stride)
            # -inf padding: a padded cell must never win the max (TF semantics).
            x = pad_same(x, self.POOL_KERNEL, pool_stride, value=-math.inf)
            x = F.relu(F.max_pool2d(x, self.POOL_KERNEL, pool_stride))
        return torch.flatten(x, 1)

    def forward(self, x: torch.Tensor, state: torch.Tensor | None = None) -> torch.Tensor:
        """Q(s, .) for a batch of stacks (B, 4, 80, 80), float in [0, 1] or uint8, and, for
        a network with the flight state, their flight states (B, 3) in metres (a network
        without it ignores `state`)."""
        features = self.features(x)
        if self.flight_state:
            if state is None:
                raise ValueError("this network takes the flight state beside the frames")
            features = torch.cat([features, (state / self.state_scale).to(features.dtype)], 1)
        hidden = self.fc1(features)
        if self.norm is not None:
            hidden = self.norm(hidden)
        hidden = F.relu(hidden)
        q = self.fc2(hidden)
        if self.value is None:
            return q
        return self.value(hidden) + q - q.mean(dim=1, keepdim=True)

    @property
    def dueling(self) -> bool:
        return self.value is not None

    @property
    def layer_norm(self) -> bool:
        return self.norm is not None

    @classmethod
    def of(cls, cfg: TrainConfig) -> QNetwork:
        """The network a training configuration asks for: its head, its inputs, its norm."""
        return cls(dueling=cfg.dueling, flight_state=cfg.flight_state, layer_norm=cfg.layer_norm)

    @classmethod
    def like(cls, tensors: Mapping[str, Any]) -> QNetwork:
        """A network of the architecture these named tensors are of (a state dict or wire
        arrays): with the dueling head if they hold its `value` layer, with the flight state
        if its first FC layer takes more than the 1600 features, with the layer norm if they
        hold its `norm` gain."""
        return cls(dueling="value.weight" in tensors, flight_state=takes_flight_state(tensors),
                   layer_norm="norm.weight" in tensors)


def takes_flight_state(tensors: Mapping[str, Any]) -> bool:
    """Whether these named tensors' first FC layer takes more than the 1600 features."""
    fc1 = tensors.get("fc1.weight")
    return fc1 is not None and len(fc1.shape) == 2 and fc1.shape[1] > FLAT_FEATURES


#: Gain of the orthogonal scheme's output layers: small, so that the first Q-values are near 0
#: and the first updates set their scale (PPO's policy heads: 0.01).
HEAD_GAIN = 0.01


def initialise(net: QNetwork, scheme: str) -> QNetwork:
    """Draw `net`'s first weights by `scheme` (`common.spec.WEIGHT_INITS`) from torch's RNG.

    "torch" keeps PyTorch's defaults, which the network is built with: every weight and bias
    uniform in ±1/sqrt(fan_in), so that each layer's output is about a third of its input's
    scale and the 1600 features start small. "orthogonal" (Saxe et al. 2014, as Atari PPO
    baselines do) draws each hidden layer's weights orthogonal with ReLU's gain √2 and the
    output layers' with `HEAD_GAIN`, all biases 0, so that the features keep their input's
    scale (on 234 frames of random training flights, seeds 0-4: a mean feature of 0.26-0.43
    against 0.02-0.03) and the first Q-values are near 0. Under either, the untrained network
    takes nearly the same action on every frame (the frames are alike); the draw picks which.
    """
    check_weight_init(scheme)
    if scheme == "orthogonal":
        hidden = (net.conv1, net.conv2, net.conv3, net.fc1)
        heads = (net.fc2,) if net.value is None else (net.fc2, net.value)
        relu = nn.init.calculate_gain("relu")
        with torch.no_grad():
            for layer, gain in [(h, relu) for h in hidden] + [(h, HEAD_GAIN) for h in heads]:
                # drawn contiguous, then copied into the (channels-last) parameter
                layer.weight.copy_(nn.init.orthogonal_(torch.empty(layer.weight.shape), gain))
                layer.bias.zero_()
    return net


RESET_SHRINK = 0.5
"""BBF's shrink factor: a reset keeps this share of each convolution's weights."""

ENCODER = ("conv1", "conv2", "conv3")
"""The layers a reset shrinks and perturbs; every later one it draws anew."""


def shrink_perturb(net: QNetwork, fresh: QNetwork, shrink: float = RESET_SHRINK) -> None:
    """BBF's reset of `net` in place from a fresh draw `fresh` of the same shape: each
    convolution's tensors become shrink * theta + (1 - shrink) * phi, the fully connected
    layers' (and the layer norm's, the dueling head's) phi."""
    fresh_tensors = fresh.state_dict()
    with torch.no_grad():
        for name, tensor in net.state_dict().items():
            new = fresh_tensors[name].to(tensor.device, tensor.dtype)
            if name.split(".")[0] in ENCODER:
                tensor.lerp_(new, 1.0 - shrink)
            else:
                tensor.copy_(new)


def named_arrays(model: nn.Module) -> dict[str, np.ndarray]:
    """The state_dict as contiguous float32 numpy copies: what the wire carries."""
    return {
        name: tensor.detach().to("cpu", torch.float32).numpy().copy()
        for name, tensor in model.state_dict().items()
    }


def load_named_arrays(model: nn.Module, arrays: dict[str, np.ndarray], *,
                      share: bool = False) -> None:
    """Load wire weights into `model`; all checked before anything is written.

    Raises `ValueError` naming the tensor for a missing or unexpected name or a wrong shape,
    so a bad weights message is dropped instead of half-loaded.

    `share=True` loads without copying where it can: a parameter whose layout is the arrays'
    (C order: the fully connected layers and the biases, 91 % of the parameters) becomes a
    view of its array; the others (the channels-last conv weights) are copied. The model then
    reads the arrays' memory, so they must not change while it is in use: decoded weights are
    views of an immutable payload, which the model keeps alive. For a model that only runs
    forward passes (an actor's); one that trains must own its parameters (the default; a
    copying load also gives a shared parameter its own memory back).
    """
    expected = model.state_dict()
    missing = sorted(set(expected) - set(arrays))
    extra = sorted(set(arrays) - set(expected))
    if missing:
        raise ValueError(f"weights lack tensor(s): {', '.join(missing)}")
    if extra:
        raise ValueError(f"unexpected weight tensor(s): {', '.join(extra)}")
    for name, ref in expected.items():
        shape = tuple(np.shape(arrays[name]))
        if shape != tuple(ref.shape):
            raise ValueError(f"tensor {name}: shape {shape}, expected {tuple(ref.shape)}")
    params = dict(model.named_parameters())
    shared: set[str] = model.__dict__.setdefault("_shared_with_arrays", set())
    with torch.no_grad(), warnings.catch_warnings():
        # torch warns that it cannot mark a view of read-only memory read-only; nothing here
        # writes to it (forward passes only, as the docstring requires).
        warnings.filterwarnings("ignore", "The given NumPy array is not writable")
        for name, ref in expected.items():
            a = arrays[name]
            if (share and name in params and ref.is_contiguous() and a.dtype == np.float32
                    and a.flags.c_contiguous):
                params[name].data = torch.from_numpy(a)
                shared.add(name)
            elif name in shared:  # a view of earlier arrays: never write into those
                params[name].data = torch.from_numpy(np.array(a, np.float32))
                shared.discard(name)
            else:
                # One copy, straight into the parameter (state_dict tensors share their
                # storage); numpy copies from a read-only array where torch would not.
                np.copyto(ref.numpy(), a, casting="same_kind")


def q_values(model: nn.Module, obs: np.ndarray, state: np.ndarray | None = None) -> np.ndarray:
    """Q(obs, ·) for uint8 stacks (B, 4, 80, 80) (and flight states (B, 3), for a network that
    takes them) -> float32 (B, NUM_ACTIONS)."""
    if obs.dtype != np.uint8 or obs.ndim != 4:
        raise ValueError(f"obs must be uint8 (B, 4, 80, 80), got {obs.dtype} {obs.shape}")
    if not obs.flags.writeable:  # torch.from_numpy warns on read-only arrays
        obs = obs.copy()
    device = next(model.parameters()).device
    with torch.inference_mode():
        flight = None if state is None else torch.as_tensor(
            np.asarray(state, np.float32), device=device)
        return model(torch.from_numpy(obs).to(device), flight).float().cpu().numpy()


def greedy_actions(model: nn.Module, obs: np.ndarray,
                   state: np.ndarray | None = None) -> np.ndarray:
    """argmax_a Q(obs, a) (`q_values`) -> int64 (B,) (paper §III-C); ties go to the first."""
    return q_values(model, obs, state).argmax(axis=1).astype(np.int64)


def export_onnx(model: QNetwork | QEnsemble, path: str | Path) -> Path:
    """Write `model` to `path` as ONNX (opset 20, PyTorch's torch.export-based exporter): input
    ``obs`` uint8 (N, 4, 80, 80) (and, for a network with the flight state, ``flight_state``
    float32 (N, 3) in metres), output ``q_values`` float32 (N, 13), N dynamic. The /255 and
    the flight state's scaling are inside, as in `forward`. Needs the `onnx` extra;
    `RuntimeError` says so."""
    try:
        import onnxscript  # noqa: F401  (the exporter's own dependency)
    except ImportError:
        raise RuntimeError("exporting to ONNX needs the onnx extra: "
                           "pip install 'quadnav[onnx]'") from None
    example: tuple[torch.Tensor, ...] = (torch.zeros((2, *OBS_SHAPE), dtype=torch.uint8),)
    names = ["obs"]
    if model.flight_state:
        example += (torch.zeros((2, len(FLIGHT_STATE))),)
        names.append("flight_state")
    batch = torch.export.Dim("batch", min=1, max=1 << 16)
    exporter_log = logging.getLogger("torch.onnx")
    level = exporter_log.level
    exporter_log.setLevel(logging.ERROR)  # it warns about operator sets this model never uses
    try:
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            program = torch.onnx.export(model.eval(), example, input_names=names,
                                        output_names=["q_values"],
                                        dynamic_shapes=tuple({0: batch} for _ in example),
                                        dynamo=True, verbose=False)
    finally:
        exporter_log.setLevel(level)
    program.save(str(path))
    return Path(path)
