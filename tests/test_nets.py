"""The Gaussian ensemble's standardization."""

import torch

from ghp_pyro.nets import GaussianEnsemble


def test_standardization_leaves_constant_columns_unscaled() -> None:
    # A column that never varied in the data (a joint at rest, a delta that is always 0) must
    # not get a near-zero scale: a later deviation of 0.01 would reach the net as 10^4.
    torch.manual_seed(0)
    net = GaussianEnsemble((3,), 0, 2, (8,), 2)
    inputs = torch.randn(100, 3) * torch.tensor([2.0, 0.5, 0.0]) + torch.tensor([1.0, 0.0, 4.0])
    targets = torch.cat([torch.randn(100, 1) * 3.0, torch.full((100, 1), -0.2)], 1)
    net.fit_normalizer(inputs, targets)
    torch.testing.assert_close(net.input_scale[:2], inputs[:, :2].std(0))
    torch.testing.assert_close(net.target_scale[:1], targets[:, :1].std(0))
    assert net.input_scale[2].item() == 1.0 and net.target_scale[1].item() == 1.0
    torch.testing.assert_close(net.input_loc, inputs.mean(0))
    torch.testing.assert_close(net.target_loc, targets.mean(0))
