import pytest
import torch

from rp2build.train.models import GammaNet, ModelSpec, RPANet, make_model


@pytest.mark.parametrize("name", ["rpanet", "gammanet"])
@pytest.mark.parametrize(("h", "w"), [(32, 64), (36, 60)])
def test_gamma_map_has_the_input_size_and_starts_at_zero(name, h, w):
    torch.manual_seed(0)
    model = make_model(ModelSpec(model=name, channels=8, attention_field=3))
    assert isinstance(model, RPANet if name == "rpanet" else GammaNet)
    with torch.no_grad():
        gamma = model(torch.rand(2, 3, h, w), torch.rand(2, 3, h, w))
    assert gamma.shape == (2, 1, h, w)
    assert float(gamma.abs().max()) == 0.0  # zero-initialised output: the homography alone


@pytest.mark.parametrize("stop", [True, False])
def test_stop_gradient_on_the_warped_branch(stop):
    torch.manual_seed(0)
    model = RPANet(ModelSpec(channels=8, attention_field=3, stop_gradient=stop))
    torch.nn.init.normal_(model.head.out.weight, std=0.1)
    target = torch.rand(1, 3, 16, 24, requires_grad=True)
    warped = torch.rand(1, 3, 16, 24, requires_grad=True)
    model(target, warped).sum().backward()
    assert float(target.grad.abs().sum()) > 0
    # the warped image still reaches the output through K and V, but not through the encoder
    enc_w = sum(float(p.grad.abs().sum()) for p in model.encoder.parameters())
    assert enc_w > 0
    if stop:
        assert warped.grad is None or float(warped.grad.abs().sum()) == 0.0
    else:
        assert float(warped.grad.abs().sum()) > 0


def test_targetnet_sees_only_the_target():
    import torch

    from rp2build.train.models import ModelSpec, make_model

    torch.manual_seed(0)
    net = make_model(ModelSpec(model="targetnet", channels=8))
    for p in net.parameters():  # leave the zero-initialised output layer's regime: random weights everywhere
        torch.nn.init.normal_(p, std=0.1)
    t = torch.rand(1, 3, 32, 64)
    a = net(t, torch.rand(1, 3, 32, 64))
    b = net(t, torch.rand(1, 3, 32, 64))
    assert a.shape == (1, 1, 32, 64) and torch.equal(a, b) and a.abs().max() > 0
