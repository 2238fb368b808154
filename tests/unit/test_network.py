"""The Q-network (docs/design.md §2.1): shapes, parameter count, padding, wire helpers."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from common.ensemble import QEnsemble
from common.network import (
    FLAT_FEATURES,
    NUM_ACTIONS,
    QNetwork,
    greedy_actions,
    load_named_arrays,
    named_arrays,
    pad_same,
    same_padding,
)


@pytest.fixture
def model() -> QNetwork:
    torch.manual_seed(0)
    return QNetwork()


def test_output_and_flatten_shapes(model: QNetwork) -> None:
    x = torch.rand(3, 4, 80, 80)
    flat = model.features(x)  # the real tensor that enters fc1
    assert FLAT_FEATURES == 1600 and NUM_ACTIONS == 13
    assert flat.shape == (3, FLAT_FEATURES)
    assert model(x).shape == (3, NUM_ACTIONS)


def test_parameter_count_is_hand_computed(model: QNetwork) -> None:
    # conv1 8*8*4*32 + 32    =   8,224
    # conv2 4*4*32*64 + 64   =  32,832
    # conv3 3*3*64*64 + 64   =  36,928
    # fc1   1600*512 + 512   = 819,712
    # fc2   512*13 + 13      =   6,669
    # total                  = 904,365
    assert sum(p.numel() for p in model.parameters()) == 904_365


@pytest.mark.parametrize(
    ("size", "kernel", "stride", "expected"),
    [
        (80, 8, 2, (3, 3)),  # conv1: 80 -> 40
        (40, 2, 2, (0, 0)),  # pool1: 40 -> 20
        (20, 4, 2, (1, 1)),  # conv2: 20 -> 10
        (10, 2, 1, (0, 1)),  # pool2: 10 -> 10, the extra pad on the right (TF)
        (10, 3, 2, (0, 1)),  # conv3: 10 -> 5
        (5, 2, 1, (0, 1)),  # pool3: 5 -> 5
    ],
)
def test_tf_same_padding(size: int, kernel: int, stride: int, expected: tuple[int, int]) -> None:
    assert same_padding(size, kernel, stride) == expected


def test_pool_padding_never_wins_the_max() -> None:
    x = -torch.ones(1, 1, 5, 5)  # all negative: a zero pad would leak into the max
    padded = pad_same(x, 2, 1, value=-float("inf"))
    assert padded.shape == (1, 1, 6, 6)
    out = torch.nn.functional.max_pool2d(padded, 2, 1)
    assert out.shape == (1, 1, 5, 5) and torch.all(out == -1)


def test_uint8_and_float_inputs_agree(model: QNetwork) -> None:
    rng = np.random.default_rng(1)
    obs = rng.integers(0, 256, (2, 4, 80, 80), dtype=np.uint8)
    q_uint8 = model(torch.from_numpy(obs))
    q_float = model(torch.from_numpy(obs).float() / 255.0)
    torch.testing.assert_close(q_uint8, q_float)


def plain_forward(model: QNetwork, x: torch.Tensor) -> torch.Tensor:
    """The network as the paper draws it: x / 255, then per block TF-same pad, conv, ReLU,
    pad with -inf, max-pool; then the two fully connected layers."""
    x = x.float() / 255.0
    for conv, (kernel, stride, pool_stride) in zip(
            (model.conv1, model.conv2, model.conv3), QNetwork.BLOCKS, strict=True):
        x = torch.relu(conv(pad_same(x, kernel, stride)))
        x = torch.nn.functional.max_pool2d(pad_same(x, 2, pool_stride, value=-float("inf")),
                                           2, pool_stride)
    return model.fc2(torch.relu(model.fc1(torch.flatten(x, 1))))


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_the_cheaper_forward_is_the_plain_network(model: QNetwork, precision: str) -> None:
    """Scaling conv1's weights instead of the input, and ReLU after the pool, change neither
    the Q-values nor the gradients (beyond rounding)."""
    obs = torch.from_numpy(np.random.default_rng(3).integers(0, 256, (4, 4, 80, 80),
                                                             dtype=np.uint8))
    tolerance = {"fp32": {}, "bf16": {"atol": 0.05, "rtol": 0.05}}[precision]
    outs, grads = [], []
    for forward in (model.forward, lambda x: plain_forward(model, x)):
        model.zero_grad()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"):
            q = forward(obs).float()
        q.sum().backward()
        outs.append(q.detach())
        grads.append(torch.cat([p.grad.flatten() for p in model.parameters()]))
    torch.testing.assert_close(outs[0], outs[1], **tolerance)
    if precision == "fp32":
        torch.testing.assert_close(grads[0], grads[1], atol=1e-5, rtol=1e-4)
    else:  # bf16 rounds differently on the two paths: the gradients still point one way
        cosine = torch.nn.functional.cosine_similarity(grads[0], grads[1], dim=0)
        assert cosine > 0.99


def test_greedy_actions(model: QNetwork) -> None:
    obs = np.random.default_rng(2).integers(0, 256, (5, 4, 80, 80), dtype=np.uint8)
    obs.flags.writeable = False  # as when decoded from wire bytes
    actions = greedy_actions(model, obs)
    assert actions.dtype == np.int64 and actions.shape == (5,)
    expected = model(torch.from_numpy(obs.copy())).argmax(1).numpy()
    np.testing.assert_array_equal(actions, expected)
    with pytest.raises(ValueError):
        greedy_actions(model, obs.astype(np.float32))


def test_named_arrays_round_trip(model: QNetwork) -> None:
    arrays = named_arrays(model)
    assert set(arrays) == set(model.state_dict())
    assert all(a.dtype == np.float32 and a.flags.c_contiguous for a in arrays.values())
    torch.manual_seed(99)
    other = QNetwork()
    load_named_arrays(other, arrays)
    x = torch.rand(2, 4, 80, 80)
    torch.testing.assert_close(other(x), model(x), rtol=0, atol=0)
    # They are copies: changing them does not touch either model.
    arrays["fc2.bias"][:] = 123.0
    assert not torch.any(model.fc2.bias == 123.0) and not torch.any(other.fc2.bias == 123.0)


def test_load_named_arrays_accepts_read_only_arrays(model: QNetwork) -> None:
    arrays = {}
    for name, a in named_arrays(model).items():
        view = np.frombuffer(a.tobytes(), np.float32).reshape(a.shape)  # read-only, as off the wire
        arrays[name] = view
    other = QNetwork()
    load_named_arrays(other, arrays)
    torch.testing.assert_close(other.conv1.weight, model.conv1.weight, rtol=0, atol=0)



def test_load_named_arrays_can_share_the_decoded_message(model: QNetwork) -> None:
    """`share=True` (an actor's load): the fully connected layers become views of the decoded
    payload, the channels-last conv weights are copied in their layout; same outputs."""
    from common.protocol import wire

    w = wire.decode_weights(wire.encode(wire.Weights(1, named_arrays(model), 0, 0.1)))
    other = QNetwork().eval()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # torch's read-only warning stays inside
        load_named_arrays(other, w.tensors, share=True)
    x = torch.rand(2, 4, 80, 80)
    torch.testing.assert_close(other(x), model(x), rtol=0, atol=0)
    assert other.fc1.weight.data_ptr() == w.tensors["fc1.weight"].ctypes.data
    assert other.conv1.weight.data_ptr() != w.tensors["conv1.weight"].ctypes.data
    assert other.conv1.weight.is_contiguous(memory_format=torch.channels_last)
    fresh = QNetwork()
    load_named_arrays(other, named_arrays(fresh))  # a copy again, into its own memory
    assert other.fc1.weight.data_ptr() != w.tensors["fc1.weight"].ctypes.data
    np.testing.assert_array_equal(w.tensors["fc1.weight"], named_arrays(model)["fc1.weight"])
    torch.testing.assert_close(other(x), fresh(x), rtol=0, atol=0)

@pytest.mark.parametrize("fault", ["shape", "missing", "extra"])
def test_load_named_arrays_rejects_bad_weights(model: QNetwork, fault: str) -> None:
    arrays = named_arrays(model)
    before = named_arrays(model)
    if fault == "shape":
        arrays["conv2.weight"] = np.zeros((64, 32, 4, 5), np.float32)
        name = "conv2.weight"
    elif fault == "missing":
        del arrays["fc1.bias"]
        name = "fc1.bias"
    else:
        arrays["fc3.weight"] = np.zeros((1,), np.float32)
        name = "fc3.weight"
    with pytest.raises(ValueError, match=name.replace(".", r"\.")):
        load_named_arrays(model, arrays)
    after = named_arrays(model)  # nothing was half-loaded
    assert all(np.array_equal(before[k], after[k]) for k in before)


def test_the_dueling_head_is_value_plus_centred_advantages() -> None:
    torch.manual_seed(0)
    net = QNetwork(dueling=True)
    assert net.dueling and not QNetwork().dueling
    assert sum(p.numel() for p in net.parameters()) == 904_365 + 512 + 1
    x = torch.rand(5, 4, 80, 80)
    hidden = torch.relu(net.fc1(net.features(x)))
    advantages, value = net.fc2(hidden), net.value(hidden)
    q = net(x)
    assert torch.allclose(q, value + advantages - advantages.mean(dim=1, keepdim=True),
                          atol=1e-6)
    assert torch.allclose(q.mean(dim=1, keepdim=True), value, atol=1e-5)  # V: the mean Q
    # the architecture travels with the tensors, and a mismatch is a clear error
    arrays = named_arrays(net)
    assert QNetwork.like(arrays).dueling and not QNetwork.like(named_arrays(QNetwork())).dueling
    with pytest.raises(ValueError, match="value.weight"):
        load_named_arrays(QNetwork(), arrays)
    other = QNetwork.like(arrays)
    load_named_arrays(other, arrays)
    assert torch.equal(other(x), q)


def test_the_flight_state_enters_fc1_beside_the_features_scaled() -> None:
    torch.manual_seed(0)
    net = QNetwork(flight_state=True)
    assert sum(p.numel() for p in net.parameters()) == 904_365 + 3 * 512
    x = torch.randint(0, 256, (2, 4, 80, 80), dtype=torch.uint8)
    state = torch.tensor([[-2.0, 30.0, 2.0], [4.0, 5.0, 8.0]])
    scaled = state / torch.tensor([8.0, 40.0, 8.0])
    hidden = torch.relu(net.fc1(torch.cat([net.features(x), scaled], 1)))
    assert torch.allclose(net(x, state), net.fc2(hidden), atol=1e-6)
    assert not torch.allclose(net(x, state), net(x, torch.zeros_like(state)))
    with pytest.raises(ValueError, match="flight state"):
        net(x)
    # a network without it ignores a state; the architecture travels with the tensors
    plain = QNetwork()
    assert torch.equal(plain(x, state), plain(x))
    assert QNetwork.like(named_arrays(net)).flight_state
    assert not QNetwork.like(named_arrays(plain)).flight_state
    with pytest.raises(ValueError, match="fc1.weight"):
        load_named_arrays(plain, named_arrays(net))
    actions = greedy_actions(net, x.numpy(), state.numpy())
    assert actions.tolist() == net(x, state).argmax(1).tolist()


def test_the_layer_norm_normalises_fc1_before_its_relu_and_travels_with_the_tensors() -> None:
    torch.manual_seed(0)
    net = QNetwork(layer_norm=True)
    assert sum(p.numel() for p in net.parameters()) == 904_365 + 2 * 512
    with torch.no_grad():  # a gain and bias of its own, so that they are seen to apply
        net.norm.weight.uniform_(0.5, 1.5)
        net.norm.bias.uniform_(-0.1, 0.1)
    x = torch.randint(0, 256, (3, 4, 80, 80), dtype=torch.uint8)
    pre = net.fc1(net.features(x))
    normed = (pre - pre.mean(1, keepdim=True)) / torch.sqrt(pre.var(1, unbiased=False,
                                                                    keepdim=True) + 1e-5)
    hidden = torch.relu(normed * net.norm.weight + net.norm.bias)
    assert torch.allclose(net(x), net.fc2(hidden), atol=1e-5)
    # the architecture travels with the tensors, and a mismatch is a clear error
    arrays = named_arrays(net)
    assert QNetwork.like(arrays).layer_norm
    assert not QNetwork.like(named_arrays(QNetwork())).layer_norm
    with pytest.raises(ValueError, match="norm.weight"):
        load_named_arrays(QNetwork(), arrays)
    other = QNetwork.like(arrays)
    load_named_arrays(other, arrays)
    assert torch.equal(other(x), net(x))


def test_an_ensemble_acts_on_the_mean_of_its_networks_q_values() -> None:
    torch.manual_seed(0)
    a, b = QNetwork().eval(), QNetwork().eval()
    x = torch.rand(5, 4, 80, 80)
    with torch.no_grad():
        torch.testing.assert_close(QEnsemble([a]).eval()(x), a(x))
        both = QEnsemble([a, b]).eval()(x)
        torch.testing.assert_close(both, (a(x) + b(x)) / 2)
    obs = (np.random.default_rng(0).random((5, 4, 80, 80)) * 255).astype(np.uint8)
    np.testing.assert_array_equal(greedy_actions(QEnsemble([a, b]), obs),
                                  greedy_actions_of_mean(a, b, obs))
    with pytest.raises(ValueError, match="flight state"):
        QEnsemble([a, QNetwork(flight_state=True)])
    with pytest.raises(ValueError, match="at least one"):
        QEnsemble([])


class _Fixed(torch.nn.Module):
    """A network whose Q-values are these, whatever it sees."""

    flight_state = False

    def __init__(self, q: list[float]) -> None:
        super().__init__()
        self.q = torch.tensor([q])

    def forward(self, x: torch.Tensor, state: torch.Tensor | None = None) -> torch.Tensor:
        return self.q.expand(len(x), -1)


def test_a_pessimistic_ensemble_takes_the_action_its_networks_agree_on() -> None:
    # action 0: both say 5 (mean 5, spread 0); action 1: 8 and 3 (mean 5.5, spread 2.5)
    nets = [_Fixed([5.0, 8.0]), _Fixed([5.0, 3.0])]
    x = torch.zeros(2, 4, 80, 80)
    assert QEnsemble(nets)(x).argmax(dim=1).tolist() == [1, 1]
    cautious = QEnsemble(nets, pessimism=1.0)(x)
    torch.testing.assert_close(cautious, torch.tensor([[5.0, 3.0]] * 2))
    assert cautious.argmax(dim=1).tolist() == [0, 0]
    assert QEnsemble(nets, pessimism=0.1)(x).argmax(dim=1).tolist() == [1, 1]  # 5.25 > 5
    # optimistic (k < 0): the action one of them values highly, by the mean plus the spread
    nets = [_Fixed([6.0, 8.0]), _Fixed([6.0, 3.0])]  # action 0: mean 6, spread 0
    assert QEnsemble(nets)(x).argmax(dim=1).tolist() == [0, 0]  # 6 > 5.5
    torch.testing.assert_close(QEnsemble(nets, pessimism=-1.0)(x),
                               torch.tensor([[6.0, 8.0]] * 2))
    for bad in (float("nan"), float("inf")):
        with pytest.raises(ValueError, match="pessimism"):
            QEnsemble(nets, pessimism=bad)


def greedy_actions_of_mean(a: QNetwork, b: QNetwork, obs: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        x = torch.from_numpy(obs)
        return ((a(x) + b(x)) / 2).argmax(dim=1).numpy()
