"""Models trained elsewhere (``nlc.external``) and claims of the field's form (``nlc.band``)."""
import json

import pytest
import torch
from torch import nn

import nlc.controllers as controllers
import systems
from nlc.band import certify_band
from nlc.external import controller_from_torch, sequential_symbolic, vnet_from_torch
from nlc.lqr import lyapunov_lmi
from nlc.premises import check_premises
from nlc_registry import ParameterError
from systems.expr import TORCH

LAYERS = {"tanh": nn.Tanh, "sigmoid": nn.Sigmoid, "relu": nn.ReLU, "leaky_relu": lambda: nn.LeakyReLU(0.1),
          "softplus": nn.Softplus, "softplus_beta2": lambda: nn.Softplus(beta=2.0), "hardtanh": lambda: nn.Hardtanh(-0.3, 0.4),
          "relu6": nn.ReLU6, "identity": nn.Identity}


def _net(act, n=2, out=1, seed=0):
    torch.manual_seed(seed)
    return nn.Sequential(nn.Linear(n, 6), act(), nn.Sequential(nn.Linear(6, 5), act()), nn.Linear(5, out)).double()


@pytest.mark.parametrize("layer", sorted(LAYERS))
def test_each_layer_translates_to_the_same_function(layer):
    net = _net(LAYERS[layer])
    x = 2 * torch.rand(10_000, 2, generator=torch.Generator().manual_seed(1), dtype=torch.float64) - 1
    with torch.no_grad():
        torch.testing.assert_close(sequential_symbolic(net)(x, TORCH), net(x), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("layer", sorted(LAYERS))
@pytest.mark.parametrize("scale", [None, 2.5])
def test_wrapped_models_pass_the_premises(layer, scale):
    # torch == symbolic on 100,000 points and every namespace's enclosure holding torch's value
    sys_ = systems.make("pendulum_small_torque")  # saturated input: the clamp after the output map
    v = vnet_from_torch(_net(LAYERS[layer], seed=2), centre=True)
    u = controller_from_torch(_net(LAYERS[layer], seed=3), sys_, scale=scale)
    assert check_premises(sys_, v, u) is None
    assert float(v(torch.zeros(1, 2, dtype=torch.float64))) == 0.0
    assert float(u(torch.zeros(1, 2, dtype=torch.float64)).abs().max()) == 0.0


def test_an_unsupported_layer_is_one_error_naming_it():
    net = nn.Sequential(nn.Linear(2, 4), nn.ELU(), nn.Linear(4, 1))
    with pytest.raises(ParameterError, match="layer ELU"):
        vnet_from_torch(net)
    with pytest.raises(ParameterError, match="one output"):
        vnet_from_torch(nn.Sequential(nn.Linear(2, 3)))
    with pytest.raises(ParameterError, match="maps 2 -> 2"):
        controller_from_torch(nn.Sequential(nn.Linear(2, 2)), systems.make("van_der_pol"))


def _trained_van_der_pol(steps=600):
    """V = Sigmoid(MLP(x)) (V(0) != 0) and u = 3 tanh(h(x) - h(0)), fitted on (-0.3, 0.3)^2 to the
    LQR closed loop's quadratic with a Lyapunov risk: the architecture of the field's released models."""
    torch.manual_seed(0)
    s = systems.make("van_der_pol")
    K = controllers.make("linear", s).double().K.detach()
    A, B = s.linearize()
    P = torch.as_tensor(lyapunov_lmi(A - B @ K.numpy()))
    x = 0.6 * torch.rand(1024, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64) - 0.3
    q = ((x @ P) * x).sum(-1)
    target = torch.sigmoid(6 * q / q.max() - 4)
    V = nn.Sequential(nn.Linear(2, 16), nn.Tanh(), nn.Linear(16, 16), nn.Tanh(), nn.Linear(16, 1), nn.Sigmoid()).double()
    h = nn.Sequential(nn.Linear(2, 8), nn.Tanh(), nn.Linear(8, 1)).double()
    opt = torch.optim.Adam(list(V.parameters()) + list(h.parameters()), lr=1e-2)
    zero = torch.zeros(1, 2, dtype=torch.float64)
    for _ in range(steps):
        opt.zero_grad()
        xg = x.clone().requires_grad_(True)
        v = V(xg)[:, 0]
        u = 3 * torch.tanh(h(xg) - h(zero))
        (g,) = torch.autograd.grad(v.sum(), xg, create_graph=True)
        vdot = (g * s.f(xg, u)).sum(-1)
        loss = ((v - target) ** 2).mean() + torch.relu(vdot + 0.02 * (v - 0.03)).mean() \
            + ((u[:, 0] + (x @ K.T)[:, 0]) ** 2).mean()
        loss.backward()
        opt.step()
    return s, V, h


@pytest.fixture(scope="module")
def saved_models(tmp_path_factory):
    d = tmp_path_factory.mktemp("models")
    s, V, h = _trained_van_der_pol()
    torch.save(V, d / "V.pt")
    torch.save(h, d / "u.pt")
    return s, V, h, d


def test_a_band_claim_is_certified_and_a_wrong_one_refuted(saved_models):
    s, V, h, _ = saved_models
    v, u = vnet_from_torch(V), controller_from_torch(h, s, scale=3.0)
    box = systems.Box.symmetric([0.3, 0.3])
    cert = certify_band(s, v, u, 0.06, 0.2, box=box, max_boxes=200_000)
    assert cert.certified and "0.06 <= V(x) <= 0.2" in cert.proved and "{V < c1}" in cert.not_proved
    x = box.grid(300)
    vv, g = v.value_and_grad(x)
    inside = (vv >= 0.06) & (vv <= 0.2)
    vdot = (g * s.f(x, u(x))).sum(-1)[inside]
    assert (vdot < 0).all()
    # the reported margin is proved: no sampled point of the band has -V' below it
    assert cert.margin is not None and 0 < cert.margin <= float((-vdot).min())
    assert "-V' >= " in cert.reason
    wrong = certify_band(s, v, u, 0.06, 0.9, box=systems.Box.symmetric([1.0, 1.0]), max_boxes=200_000)
    assert wrong.status == "counterexamples" and len(wrong.counterexamples)
    vw, gw = v.value_and_grad(wrong.counterexamples)
    assert ((gw * s.f(wrong.counterexamples, u(wrong.counterexamples))).sum(-1) >= 0).all()
    assert ((vw >= 0.06) & (vw <= 0.9)).all()


def test_the_cli_proves_a_band_claim_on_saved_models(saved_models, capsys):
    from nlc.verify import main
    _, _, _, d = saved_models
    base = ["--system", "van_der_pol", "--vnet-from", str(d / "V.pt"), "--controller-from", str(d / "u.pt"),
            "--controller-scale", "3", "--json", "--max-boxes", "200000"]
    assert main(base + ["--band", "0.06", "0.2", "--box", "0.3,0.3"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["certified"] and out["status"] == "certified" and out["box"] == [[-0.3, -0.3], [0.3, 0.3]]
    assert main(base + ["--band", "0.06", "0.9", "--box", "1,1"]) == 1
    out = json.loads(capsys.readouterr().out)
    assert out["status"] == "counterexamples" and out["n_counterexamples"] > 0
    assert main(base + ["--band", "0.06", "0.2", "--box", "0.3"]) == 2
    assert "--box has 1 half-widths" in capsys.readouterr().err
    # without --band: this project's certificate (a region of attraction) on V - V(0)
    assert main(base + ["--box", "0.3,0.3"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["certified"] and out["level"] > 0 and 0 < out["area_fraction"] <= 1


def _to_onnx(net, path):
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice
        torch.onnx.export(net, (torch.zeros(1, net[0].in_features, dtype=torch.float64),), str(path), dynamo=False)
    return path


@pytest.mark.parametrize("layer", sorted(LAYERS))
def test_each_layer_reads_back_from_onnx(layer, tmp_path):
    pytest.importorskip("onnx")
    from nlc.external import sequential_from_onnx
    net = _net(LAYERS[layer], seed=4)
    back = sequential_from_onnx(_to_onnx(nn.Sequential(*_flat(net)), tmp_path / "m.onnx"))
    x = 2 * torch.rand(10_000, 2, generator=torch.Generator().manual_seed(5), dtype=torch.float64) - 1
    with torch.no_grad():
        # ONNX stores LeakyRelu's slope as a float32: the network read back is that network
        torch.testing.assert_close(back(x), net(x), rtol=1e-7, atol=1e-7)
        torch.testing.assert_close(sequential_symbolic(back)(x, TORCH), back(x), rtol=1e-12, atol=1e-12)
    assert check_premises(systems.make("van_der_pol"), vnet_from_torch(back, centre=True),
                          controllers.make("none", systems.make("van_der_pol")).double()) is None


def _flat(net):
    return [m for m in net.modules() if not isinstance(m, nn.Sequential)]


def test_an_unsupported_onnx_node_is_one_error_naming_it(tmp_path):
    onnx = pytest.importorskip("onnx")
    import numpy as np
    from onnx import TensorProto, helper, numpy_helper
    from nlc.external import sequential_from_onnx
    W = numpy_helper.from_array(np.ones((2, 3)), "W")
    b = numpy_helper.from_array(np.zeros(3), "b")
    x = helper.make_tensor_value_info("x", TensorProto.DOUBLE, [1, 2])
    y = helper.make_tensor_value_info("y", TensorProto.DOUBLE, [1, 3])

    def graph(*nodes):
        return helper.make_model(helper.make_graph(list(nodes), "g", [x], [y], [W, b]))

    ok = graph(helper.make_node("MatMul", ["x", "W"], ["h"]), helper.make_node("Add", ["h", "b"], ["y"]))
    net = sequential_from_onnx(ok)
    assert net[0].weight.shape == (3, 2) and torch.equal(net[0].bias, torch.zeros(3, dtype=torch.float64))
    bad = graph(helper.make_node("MatMul", ["x", "W"], ["h"]), helper.make_node("Elu", ["h"], ["y"]))
    with pytest.raises(ParameterError, match="type Elu is not supported"):
        sequential_from_onnx(bad)
    branch = graph(helper.make_node("MatMul", ["x", "W"], ["h"]), helper.make_node("Tanh", ["x"], ["y"]))
    with pytest.raises(ParameterError, match="chain"):
        sequential_from_onnx(branch)
    (tmp_path / "junk.onnx").write_bytes(b"not a model")
    with pytest.raises(ParameterError, match="cannot read the ONNX file"):
        sequential_from_onnx(tmp_path / "junk.onnx")
    assert isinstance(onnx.ModelProto(), onnx.ModelProto)


def test_the_cli_proves_a_band_claim_on_onnx_models(saved_models, capsys):
    pytest.importorskip("onnx")
    from nlc.verify import main
    _, V, h, d = saved_models
    vp, up = _to_onnx(V, d / "V.onnx"), _to_onnx(h, d / "u.onnx")
    args = ["--system", "van_der_pol", "--vnet-from", str(vp), "--controller-from", str(up), "--controller-scale", "3",
            "--json", "--max-boxes", "200000", "--band", "0.06", "0.2", "--box", "0.3,0.3"]
    assert main(args) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["certified"] and out["margin"] > 0
