import pytest
import torch

from rp2build.errors import ShapeError
from rp2build.train.attention import LocalCrossAttention


@pytest.mark.parametrize(("field", "dilation"), [(3, 1), (5, 2), (9, 1)])
def test_shapes_and_normalisation(field, dilation):
    torch.manual_seed(0)
    att = LocalCrossAttention(8, 6, dim=4, value_dim=5, field=field, dilation=dilation)
    y, a = att(torch.rand(2, 8, 7, 11), torch.rand(2, 6, 7, 11))
    assert y.shape == (2, 5, 7, 11)
    assert a.shape == (2, field * field, 7, 11)
    torch.testing.assert_close(a.sum(1), torch.ones(2, 7, 11))
    assert att.offsets.shape == (field * field, 2)
    half = dilation * (field // 2)
    assert att.offsets.min() == -half and att.offsets.max() == half
    # offsets that leave the map get no weight: at the top-left pixel every offset with dy < 0 or dx < 0
    off = att.offsets
    outside = (off[:, 0] < 0) | (off[:, 1] < 0)
    assert float(a.detach()[:, outside, 0, 0].abs().max()) == 0.0


def test_relative_embedding_is_added_to_the_values():
    torch.manual_seed(0)
    att = LocalCrossAttention(4, 4, dim=4, value_dim=3, field=3)
    q, o = torch.rand(1, 4, 5, 5), torch.rand(1, 4, 5, 5)
    y0, a = att(q, o)
    with torch.no_grad():
        att.relative.copy_(torch.arange(27, dtype=torch.float32).reshape(9, 3))
    y1, _ = att(q, o)
    torch.testing.assert_close(y1 - y0, torch.einsum("bjhw,jc->bchw", a, att.relative.detach()))
    assert LocalCrossAttention(4, 4, field=3, relative_embedding=False).relative is None


def test_attention_finds_a_shift_with_the_documented_offset_convention():
    # other(y, x) = query(y, x - 2): the match of query pixel o sits at o + (dx, dy) = (+2, 0)
    torch.manual_seed(0)
    c = 16
    att = LocalCrossAttention(c, c, dim=c, value_dim=2, field=5, dilation=1)
    with torch.no_grad():
        for conv in (att.to_q, att.to_k):
            conv.weight.copy_(torch.eye(c)[:, :, None, None] * 12.0)
            conv.bias.zero_()
    query = torch.nn.functional.normalize(torch.randn(1, c, 9, 12), dim=1)  # q . k is largest for k = q
    other = torch.roll(query, shifts=2, dims=-1)
    _, a = att(query, other)
    offset = att.expected_offset(a)[0, :, 3:6, 3:8]
    torch.testing.assert_close(offset[0], torch.full_like(offset[0], 2.0), atol=0.05, rtol=0)
    torch.testing.assert_close(offset[1], torch.zeros_like(offset[1]), atol=0.05, rtol=0)


def test_bad_arguments():
    with pytest.raises(ShapeError):
        LocalCrossAttention(4, 4, field=4)
    with pytest.raises(ShapeError):
        LocalCrossAttention(4, 4, dilation=0)
    att = LocalCrossAttention(4, 4, field=3)
    with pytest.raises(ShapeError):
        att(torch.rand(1, 4, 5, 5), torch.rand(1, 4, 5, 6))
