"""The network is Table I of the paper, with a 72x96 output for a 72x96 input."""

from __future__ import annotations

import pytest
import torch

from followerml.model import TABLE_I, FollowerNet, layer_list


def test_output_shape_72x96() -> None:
    net = FollowerNet()
    y = net(torch.rand(3, 1, 72, 96))
    assert y.shape == (3, 1, 72, 96)
    assert (y >= 0).all()  # final ReLU


@pytest.mark.parametrize("hw", [(48, 64), (144, 192), (8, 8)])
def test_multiples_of_8_keep_their_size(hw: tuple[int, int]) -> None:
    assert FollowerNet()(torch.rand(1, 1, *hw)).shape == (1, 1, *hw)


def test_layer_list_is_table_i() -> None:
    assert layer_list(FollowerNet()) == list(TABLE_I)
    assert TABLE_I[0] == ("conv", 1, 32, 5, 1)
    assert TABLE_I[-1] == ("deconv", 64, 1, 5, 4)


def test_parameter_count() -> None:
    # conv1 1*32*25+32, conv2 32*64*25+64, deconv1 64*32*9+32, deconv2 64*1*25+1
    expected = 832 + 51264 + 18464 + 1601
    assert sum(p.numel() for p in FollowerNet().parameters()) == expected


def test_skip_connection_uses_layer1() -> None:
    net = FollowerNet()
    assert net.deconv2.in_channels == net.deconv1.out_channels + net.conv1.out_channels


@pytest.mark.parametrize("hw", [(72, 96), (144, 192), (8, 16)])
def test_train_forward_is_the_same_function(hw: tuple[int, int]) -> None:
    """The fast training layout gives FollowerNet's output and parameter gradients."""
    from followerml.model import train_forward

    torch.manual_seed(3)
    net = FollowerNet()
    with torch.no_grad():  # a live final layer, so that gradients reach every parameter
        net.deconv2.bias.fill_(0.05)
    x = torch.rand(4, 1, *hw)
    ref = net(x)
    g = torch.randn_like(ref)
    ref_grads = torch.autograd.grad((ref * g).sum(), list(net.parameters()))
    got = train_forward(net, x)
    got_grads = torch.autograd.grad((got * g).sum(), list(net.parameters()))
    assert got.shape == ref.shape
    assert (got - ref).abs().max() <= 1e-5 * max(1.0, float(ref.detach().abs().max()))
    for (name, _), a, b in zip(net.named_parameters(), ref_grads, got_grads):
        assert (a - b).abs().max() <= 1e-4 * max(1.0, float(a.detach().abs().max())), name


def test_train_forward_gradients_hold_on_flat_images() -> None:
    """Flat regions make the 16 conv1 outputs of a pool cell tie: the fast layout splits the
    gradient among them where max pooling gives it to one, and the parameter gradients agree."""
    from followerml.model import train_forward

    torch.manual_seed(4)
    net = FollowerNet()
    with torch.no_grad():
        net.deconv2.bias.fill_(0.05)
    x = torch.zeros(3, 1, 72, 96)
    x[0] = 0.5  # one grey image
    x[1, :, 20:50, 30:70] = 1.0  # a white block on black
    x[2] = torch.rand(1, 72, 96).mul(4).round().div(4)  # four grey levels
    ref = net(x)
    g = torch.randn_like(ref)
    ref_grads = torch.autograd.grad((ref * g).sum(), list(net.parameters()))
    got_grads = torch.autograd.grad((train_forward(net, x) * g).sum(), list(net.parameters()))
    for (name, _), a, b in zip(net.named_parameters(), ref_grads, got_grads):
        assert (a - b).abs().max() <= 1e-4 * max(1.0, float(a.detach().abs().max())), name


def test_train_forward_differs_from_a_different_net() -> None:
    """The parity above can fail: another network's weights give another output."""
    from followerml.model import train_forward

    a, b = FollowerNet(), FollowerNet()
    x = torch.rand(2, 1, 72, 96)
    with torch.no_grad():
        b.conv1.weight[0, 0, 0, 0] += 1.0
        b.deconv2.bias.fill_(0.2)
        a.deconv2.bias.fill_(0.2)
        assert (train_forward(b, x) - a(x)).abs().max() > 1e-3


def test_an_exported_model_loads_back_for_a_fine_tune(tmp_path) -> None:
    """`train --init M.onnx`: the shipped model's initializers are the state dict (same names and
    shapes), so torch reproduces onnxruntime; a file that is not Table I is refused."""
    import numpy as np
    import onnxruntime as ort

    from followerml import paths, train

    onnx_path = paths.MODELS_DIR / "follower_siamese_96x72.onnx"
    model, meta = train.load_final(onnx_path)
    x = np.random.default_rng(0).random((1, 1, 72, 96), dtype=np.float32)
    with torch.no_grad():
        ours = model(torch.from_numpy(x)).numpy()
    theirs = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"]).run(None, {"frame": x})[0]
    assert np.abs(ours - theirs).max() < 1e-5
    assert meta.get("total_passes", 0) >= 100_000, f"the passes behind it, from its model card: {meta}"
    assert float(np.abs(ours).max()) > 0.01, "a network that outputs something"

    import onnx
    from onnx import helper

    g = helper.make_graph([helper.make_node("Identity", ["frame"], ["heatmap"])], "not_table_i",
                          [helper.make_tensor_value_info("frame", onnx.TensorProto.FLOAT, [1, 1, 72, 96])],
                          [helper.make_tensor_value_info("heatmap", onnx.TensorProto.FLOAT, [1, 1, 72, 96])])
    bad = tmp_path / "identity.onnx"
    onnx.save(helper.make_model(g), str(bad))
    with pytest.raises(SystemExit, match="not the Table I network"):
        train.load_final(bad)
