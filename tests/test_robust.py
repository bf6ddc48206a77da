"""Robust losses: the IRLS weight is d rho / d s against autograd, continuity at the threshold, the scale estimate."""

from __future__ import annotations

import pytest
import torch

from kornia_lk.robust import L2, MEDIAN_SAMPLES, ROBUST_NAMES, Cauchy, Huber, RobustLoss, Tukey, make_robust

LOSSES = {"l2": L2, "huber": Huber, "cauchy": Cauchy, "tukey": Tukey}


@pytest.fixture(params=sorted(LOSSES))
def loss(request) -> RobustLoss:
    return LOSSES[request.param]()


def _points(c2: float) -> torch.Tensor:
    """Squared residuals from 0 to 9 c^2, inliers and outliers, none exactly at the threshold."""
    s = torch.linspace(0.0, 9.0 * c2, 2001, dtype=torch.float64)
    return s[(s - c2).abs() > 1e-9 * c2][None]


class TestWeightIsTheDerivative:
    """The loss convention (kornia_lk.robust): ``rho`` of the squared residual norm ``s``, weight ``rho'(s)``."""

    @pytest.mark.parametrize("c2", [1e-4, 0.3, 25.0])
    def test_against_autograd(self, loss: RobustLoss, c2: float) -> None:
        squared = _points(c2).requires_grad_(True)
        scale = torch.full((1, 1), c2, dtype=torch.float64)
        cost, weight = loss.rho(squared, scale)
        (gradient,) = torch.autograd.grad(cost.sum(), squared)
        assert cost.dtype == weight.dtype == torch.float64
        torch.testing.assert_close(weight.detach(), gradient, rtol=1e-10, atol=1e-12)

    def test_per_sample_scale(self, loss: RobustLoss) -> None:
        squared = torch.rand(3, 50, dtype=torch.float64).mul(4.0).requires_grad_(True)
        scale = torch.tensor([[0.5], [1.0], [2.0]], dtype=torch.float64)
        cost, weight = loss.rho(squared, scale)
        (gradient,) = torch.autograd.grad(cost.sum(), squared)
        torch.testing.assert_close(weight.detach(), gradient, rtol=1e-10, atol=1e-12)
        for b in range(3):
            row_cost, row_weight = loss.rho(squared[b : b + 1].detach(), scale[b : b + 1])
            torch.testing.assert_close(row_cost, cost[b : b + 1].detach())
            torch.testing.assert_close(row_weight, weight[b : b + 1].detach())

    def test_inliers_are_least_squares(self, loss: RobustLoss) -> None:
        """Below the threshold every loss starts as ``rho(s) ~ s`` (weight 1 at 0)."""
        c2 = torch.ones(1, 1, dtype=torch.float64)
        cost, weight = loss.rho(torch.zeros(1, 1, dtype=torch.float64), c2)
        assert cost.item() == 0.0 and weight.item() == pytest.approx(1.0)

    def test_weights_in_unit_range_and_non_increasing(self, loss: RobustLoss) -> None:
        c2 = torch.full((1, 1), 0.7, dtype=torch.float64)
        _, weight = loss.rho(_points(0.7), c2)
        assert (weight >= 0).all() and (weight <= 1).all()
        assert (weight[0, 1:] <= weight[0, :-1] + 1e-15).all()


class TestContinuity:
    @pytest.mark.parametrize("c2", [1e-3, 1.0, 40.0])
    def test_rho_and_weight_continuous_at_the_threshold(self, loss: RobustLoss, c2: float) -> None:
        eps = 1e-9 * c2
        squared = torch.tensor([[c2 - eps, c2, c2 + eps]], dtype=torch.float64)
        cost, weight = loss.rho(squared, torch.full((1, 1), c2, dtype=torch.float64))
        torch.testing.assert_close(cost[0, 0], cost[0, 2], rtol=0, atol=1e-8 * c2)
        torch.testing.assert_close(cost[0, 1], cost[0, 2], rtol=0, atol=1e-8 * c2)
        torch.testing.assert_close(weight[0, 0], weight[0, 2], rtol=0, atol=1e-8)

    def test_values_at_the_threshold(self) -> None:
        c2 = torch.full((1, 1), 4.0, dtype=torch.float64)
        at = torch.full((1, 1), 4.0, dtype=torch.float64)
        assert Huber().rho(at, c2)[0].item() == pytest.approx(4.0)  # c^2: both branches
        assert Tukey().rho(at, c2)[0].item() == pytest.approx(4.0 / 3.0)  # c^2 / 3, constant beyond
        beyond_cost, beyond_weight = Tukey().rho(at * 10, c2)
        assert beyond_cost.item() == pytest.approx(4.0 / 3.0) and beyond_weight.item() == 0.0
        assert Cauchy().rho(at, c2)[0].item() == pytest.approx(4.0 * torch.log(torch.tensor(2.0)).item())


class TestScale:
    def test_fixed_scale(self) -> None:
        squared, mask = torch.rand(2, 10), torch.ones(2, 10)
        torch.testing.assert_close(Huber(scale=0.5).threshold(squared, mask), torch.full((2, 1), 0.25))
        torch.testing.assert_close(L2().threshold(squared, mask), torch.ones(2, 1))

    @pytest.mark.parametrize("name", ["huber", "cauchy", "tukey"])
    def test_median_of_known_norms(self, name: str) -> None:
        loss = make_robust(name)
        norms = torch.tensor([[0.1, 0.2, 0.3, 0.4, 5.0], [1.0, 2.0, 3.0, 40.0, 50.0]], dtype=torch.float64)
        c2 = loss.threshold(norms**2, torch.ones_like(norms))
        expected = (loss.tuning * 1.4826 * torch.tensor([[0.3], [3.0]], dtype=torch.float64)) ** 2
        torch.testing.assert_close(c2, expected)

    def test_masked_pixels_are_ignored(self) -> None:
        norms = torch.tensor([[0.1, 0.2, 0.3, 100.0, 200.0]])
        mask = torch.tensor([[1.0, 1.0, 1.0, 0.0, 0.0]])
        c2 = Huber().threshold(norms**2, mask)
        torch.testing.assert_close(c2, torch.tensor([[(1.345 * 1.4826 * 0.2) ** 2]]))

    def test_no_valid_pixel_falls_back_to_unit_sigma(self) -> None:
        c2 = Cauchy().threshold(torch.rand(1, 8), torch.zeros(1, 8))
        torch.testing.assert_close(c2, torch.tensor([[2.3849**2]]))

    def test_gaussian_residuals_give_their_sigma(self) -> None:
        """``1.4826 * median(|e|)`` estimates the standard deviation of Gaussian residuals."""
        sigma = 0.3
        residuals = torch.randn(1, 100_001, generator=torch.Generator().manual_seed(0), dtype=torch.float64) * sigma
        c2 = Huber().threshold(residuals**2, torch.ones_like(residuals))
        assert (c2.sqrt() / Huber.tuning).item() == pytest.approx(sigma, rel=0.02)

    def test_strided_subset_of_large_images(self) -> None:
        """Beyond MEDIAN_SAMPLES pixels the median is taken over an evenly strided subset (every 2nd here)."""
        count = 2 * MEDIAN_SAMPLES + 1
        norms = torch.where(torch.arange(count) % 2 == 0, 1.0, 100.0)[None]
        c2 = Tukey().threshold(norms**2, torch.ones_like(norms))
        torch.testing.assert_close(c2, torch.tensor([[(4.6851 * 1.4826) ** 2]]))

    def test_automatic_scale_is_constant_for_backpropagation(self) -> None:
        squared = torch.rand(1, 20, dtype=torch.float64).requires_grad_(True)
        assert not Huber().threshold(squared, torch.ones_like(squared)).requires_grad
        cost, weight = Huber()(squared, torch.ones_like(squared))
        assert cost.requires_grad and cost.shape == weight.shape == (1, 20)


class TestConstruction:
    def test_make_robust(self) -> None:
        assert isinstance(make_robust(None), L2)
        assert {name: type(make_robust(name)) for name in ROBUST_NAMES} == LOSSES
        huber = Huber(scale=0.1)
        assert make_robust(huber) is huber
        assert make_robust("cauchy", scale=2.0).scale == 2.0

    @pytest.mark.parametrize("scale", [0.0, -1.0, float("nan")])
    def test_bad_scale(self, scale: float) -> None:
        with pytest.raises(ValueError, match="scale"):
            Huber(scale=scale)

    def test_unknown_name(self) -> None:
        with pytest.raises(ValueError, match="robust must be one of"):
            make_robust("l1")
