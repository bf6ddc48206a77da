"""Warp models: analytic Jacobians against autograd, composition, frames, errors, bad input."""

from __future__ import annotations

import math

import pytest
import torch

import kornia_lk.warps.rotation as rotation_module
from kornia_lk.geometry import apply_matrix, corner_error
from kornia_lk.warps import (
    Affine,
    Homography,
    Rotation,
    Translation,
    check_intrinsics,
    intrinsics_from_fov,
    make_warp,
    scale_intrinsics,
)


def rotation_warp(batch: int | None = None, dtype=torch.float64) -> Rotation:
    K = intrinsics_from_fov(60.0, 30, 40, dtype=dtype)
    if batch is not None:
        scales = torch.linspace(0.8, 1.2, batch, dtype=dtype)
        K = K.expand(batch, 3, 3).clone()
        K[:, 0, 0] *= scales
        K[:, 1, 1] *= scales
    return Rotation(K)


WARPS = {
    "translation": lambda: Translation(),
    "affine": lambda: Affine(),
    "homography": lambda: Homography(),
    "rotation": lambda: rotation_warp(),
}


@pytest.fixture(params=sorted(WARPS))
def warp(request):
    return WARPS[request.param]()


def random_params(warp, batch: int, scale: float, seed: int = 0) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    params = torch.randn(batch, warp.num_params, generator=generator, dtype=torch.float64) * scale
    if warp.name == "homography":
        params[:, 6:] *= 1e-3
    return params


class TestJacobian:
    def test_against_autograd(self, warp):
        points = torch.rand(7, 2, dtype=torch.float64) * torch.tensor([40.0, 30.0], dtype=torch.float64)
        analytic = warp.jacobian(points)
        identity = warp.identity(1, dtype=torch.float64)
        numeric = torch.autograd.functional.jacobian(lambda p: warp.apply(p, points).reshape(-1), identity)
        numeric = numeric.reshape(7, 2, warp.num_params)
        assert analytic.shape == (1, 7, 2, warp.num_params)
        torch.testing.assert_close(analytic[0], numeric, atol=1e-10, rtol=1e-10)

    def test_batched_intrinsics(self):
        warp = rotation_warp(batch=3)
        points = torch.rand(5, 2, dtype=torch.float64) * 30
        analytic = warp.jacobian(points)
        assert analytic.shape == (3, 5, 2, 3)
        for b in range(3):
            single = Rotation(warp.K[b])
            numeric = torch.autograd.functional.jacobian(
                lambda p, single=single: single.apply(p, points).reshape(-1), single.identity(1, dtype=torch.float64)
            )
            torch.testing.assert_close(analytic[b], numeric.reshape(5, 2, 3), atol=1e-10, rtol=1e-10)


class TestParameters:
    def test_identity_is_identity_matrix(self, warp):
        matrix = warp.matrix(warp.identity(2, dtype=torch.float64))
        torch.testing.assert_close(matrix, torch.eye(3, dtype=torch.float64).expand(2, 3, 3))

    def test_matrix_roundtrip(self, warp):
        params = random_params(warp, 4, 0.1)
        torch.testing.assert_close(warp.from_matrix(warp.matrix(params)), params, atol=1e-10, rtol=1e-10)

    def test_matrix_roundtrip_up_to_scale(self, warp):
        params = random_params(warp, 3, 0.1)
        torch.testing.assert_close(warp.from_matrix(2.5 * warp.matrix(params)), params, atol=1e-10, rtol=1e-10)

    def test_compose_inverse(self, warp):
        params, delta = random_params(warp, 4, 0.1, seed=1), random_params(warp, 4, 0.05, seed=2)
        expected = warp.matrix(params) @ torch.linalg.inv(warp.matrix(delta))
        got = warp.matrix(warp.compose_inverse(params, delta))
        torch.testing.assert_close(got / got[:, 2:, 2:], expected / expected[:, 2:, 2:], atol=1e-10, rtol=1e-10)

    def test_compose_inverse_of_itself_is_identity(self, warp):
        params = random_params(warp, 3, 0.2)
        torch.testing.assert_close(warp.compose_inverse(params, params), warp.identity(3, dtype=torch.float64))

    def test_compose_inverse_of_a_singular_update_is_not_finite(self):
        """A singular ``M(dp)`` gives non-finite parameters (which stop the sample), never an error."""
        warp = Homography()
        delta = torch.tensor([[-1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0], [0.01, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]])
        composed = warp.compose_inverse(torch.zeros(2, 8), delta)
        assert not torch.isfinite(composed[0]).all() and torch.isfinite(composed[1]).all()

    def test_frame_roundtrip_and_conjugation(self, warp):
        frame = torch.tensor([[4.0, 0.0, 1.5], [0.0, 2.0, 0.5], [0.0, 0.0, 1.0]], dtype=torch.float64)
        params = random_params(warp, 3, 0.05)
        framed = warp.params_to_frame(params, frame)
        torch.testing.assert_close(warp.params_from_frame(framed, frame), params, atol=1e-10, rtol=1e-10)
        # The framed model acts on frame coordinates: F^-1 M F.
        expected = torch.linalg.inv(frame) @ warp.matrix(params) @ frame
        got = warp.in_frame(frame).matrix(framed)
        torch.testing.assert_close(got / got[:, 2:, 2:], expected / expected[:, 2:, 2:], atol=1e-9, rtol=1e-9)

    def test_jacobian_in_frame_matches_autograd(self, warp):
        frame = torch.tensor([[8.0, 0.0, 3.5], [0.0, 8.0, 3.5], [0.0, 0.0, 1.0]], dtype=torch.float64)
        framed = warp.in_frame(frame)
        points = torch.rand(4, 2, dtype=torch.float64) * 3
        numeric = torch.autograd.functional.jacobian(
            lambda p: framed.apply(p, points).reshape(-1), framed.identity(1, dtype=torch.float64)
        )
        torch.testing.assert_close(framed.jacobian(points)[0], numeric.reshape(4, 2, -1), atol=1e-10, rtol=1e-10)

    def test_dtype_follows_params(self, warp):
        params = random_params(warp, 2, 0.05).float()
        assert warp.matrix(params).dtype == torch.float32
        assert warp.compose_inverse(params, params).dtype == torch.float32


class TestErrors:
    def test_corner_error_of_translation(self):
        warp = Translation()
        shift = torch.tensor([[3.0, 4.0]])
        assert warp.error(shift, warp.identity(1), 10, 20).item() == pytest.approx(5.0)
        assert warp.error(shift, warp.matrix(shift), 10, 20).item() == pytest.approx(0.0)

    def test_corner_error_is_mean_over_corners(self):
        scale = torch.diag(torch.tensor([2.0, 2.0, 1.0]))[None]
        corners = torch.tensor([[-0.5, -0.5], [9.5, -0.5], [9.5, 4.5], [-0.5, 4.5]])
        expected = corners.norm(dim=-1).mean()
        assert corner_error(scale, torch.eye(3)[None], 5, 10).item() == pytest.approx(expected.item())

    def test_rotation_angle(self):
        warp = rotation_warp()
        axis = torch.tensor([[0.3, -0.4, 0.5]], dtype=torch.float64)
        axis = axis / axis.norm() * 0.25
        assert warp.error(axis, warp.identity(1, dtype=torch.float64)).item() == pytest.approx(0.25, abs=1e-12)
        rotation = warp.rotation_matrix(axis)
        assert warp.error(axis, rotation).item() == pytest.approx(0.0, abs=1e-7)
        tiny = torch.tensor([[1e-6, 0.0, 0.0]], dtype=torch.float64)
        assert warp.error(tiny, warp.identity(1, dtype=torch.float64)).item() == pytest.approx(1e-6, rel=1e-6)

    def test_rotation_error_of_three_axis_angles_is_not_read_as_a_matrix(self):
        warp = rotation_warp()
        axes = torch.tensor([[0.01, 0.0, 0.0], [0.0, 0.02, 0.0], [0.0, 0.0, 0.03]], dtype=torch.float64)
        torch.testing.assert_close(warp.error(axes, axes), torch.zeros(3, dtype=torch.float64), atol=1e-7, rtol=0)
        torch.testing.assert_close(warp.error(axes, warp.rotation_matrix(axes)), torch.zeros(3, dtype=torch.float64))

    def test_rotation_matrix_is_k_r_kinv(self):
        warp = rotation_warp()
        axis = torch.tensor([[0.0, 0.1, 0.0]], dtype=torch.float64)  # pan about the camera's y axis
        matrix = warp.matrix(axis)
        centre = warp.K[:2, 2].reshape(1, 2)
        moved = apply_matrix(matrix, centre)[0, 0]
        # Rays turn by +0.1 rad about y: the image centre moves right by f tan(0.1).
        assert moved[0].item() == pytest.approx(centre[0, 0].item() + warp.K[0, 0].item() * math.tan(0.1))
        assert moved[1].item() == pytest.approx(centre[0, 1].item())

    def test_rotation_from_pixel_matrix(self):
        warp = rotation_warp()
        axis = torch.tensor([[0.05, -0.02, 0.1]], dtype=torch.float64)
        torch.testing.assert_close(warp.from_matrix(3.0 * warp.matrix(axis)), axis)


class TestBadInput:
    @pytest.mark.parametrize("K", [torch.eye(4), torch.zeros(3, 3), torch.eye(3, dtype=torch.long), "K"])
    def test_rotation_rejects_bad_intrinsics(self, K):
        with pytest.raises(ValueError, match="K must"):
            Rotation(K)

    def test_rotation_needs_intrinsics_by_name(self):
        with pytest.raises(ValueError, match="rotation"):
            make_warp("rotation")

    def test_unknown_name(self):
        with pytest.raises(ValueError, match="warp must be one of"):
            make_warp("similarity")

    def test_fov_range(self):
        with pytest.raises(ValueError, match="fov_degrees"):
            intrinsics_from_fov(180.0, 10, 10)

    @pytest.mark.parametrize(
        ("K", "size_from", "size_to"),
        [(torch.eye(4), (10, 10), (5, 5)), ("K", (10, 10), (5, 5)), (torch.eye(3), (0, 10), (5, 5))],
    )
    def test_scale_intrinsics_rejects_bad_input(self, K, size_from, size_to):
        with pytest.raises(ValueError, match=r"K must|size_from"):
            scale_intrinsics(K, size_from, size_to)

    @pytest.mark.parametrize(
        ("change", "words"),
        [
            ({(0, 0): -300.0}, "positive focal lengths"),
            ({(1, 1): 0.0}, "positive focal lengths"),
            ({(0, 0): -300.0, (1, 1): -300.0, (2, 2): -1.0}, "positive focal lengths"),
            ({(2, 0): 0.01}, "last row 0 0 1"),
            ({(2, 2): 2.0}, "last row 0 0 1"),
            ({(0, 2): float("nan")}, "finite"),
            ({(0, 0): float("inf")}, "finite"),
        ],
    )
    def test_rotation_refuses_what_the_command_line_refuses(self, change, words):
        K = intrinsics_from_fov(60.0, 30, 40, dtype=torch.float64)
        for (row, column), value in change.items():
            K[row, column] = value
        with pytest.raises(ValueError, match=words):
            Rotation(K)
        batched = intrinsics_from_fov(60.0, 30, 40, dtype=torch.float64).expand(3, 3, 3).clone()
        batched[1] = K
        with pytest.raises(ValueError, match=words):
            Rotation(batched)
        with pytest.raises(ValueError, match=words):
            check_intrinsics(K, "K")

    @pytest.mark.parametrize(
        ("fov", "size", "error", "words"),
        [
            (float("nan"), (10, 10), ValueError, "fov_degrees"),
            (float("inf"), (10, 10), ValueError, "fov_degrees"),
            (-30.0, (10, 10), ValueError, "fov_degrees"),
            (True, (10, 10), TypeError, "fov_degrees"),
            ("60", (10, 10), TypeError, "fov_degrees"),
            (60.0, (0, 10), ValueError, "height"),
            (60.0, (10, -4), ValueError, "width"),
            (60.0, (10, 10.5), ValueError, "width"),
        ],
    )
    def test_fov_and_size_rules(self, fov, size, error, words):
        with pytest.raises(error, match=words):
            intrinsics_from_fov(fov, *size)
        if error is ValueError and "fov" in words:
            with pytest.raises(ValueError, match=words):
                Rotation.from_fov(fov, 10, 10)

    def test_scale_intrinsics_sizes_are_ints(self):
        with pytest.raises(ValueError, match="size_to"):
            scale_intrinsics(torch.eye(3), (10, 10), (5.5, 5))


class TestScaleIntrinsics:
    def test_maps_pixels_as_the_resize(self):
        K = intrinsics_from_fov(70.0, 100, 200, dtype=torch.float64)
        scaled = scale_intrinsics(K, (100, 200), (30, 45))
        sx, sy = 45 / 200, 30 / 100
        # A ray through original pixel x lands at resized pixel s x + (s - 1) / 2.
        rays = torch.tensor([[0.1, -0.2, 1.0], [0.0, 0.0, 1.0], [-0.3, 0.25, 1.0]], dtype=torch.float64)
        original = rays @ K.T
        resized = rays @ scaled.T
        torch.testing.assert_close(resized[:, 0], sx * original[:, 0] + (sx - 1) / 2)
        torch.testing.assert_close(resized[:, 1], sy * original[:, 1] + (sy - 1) / 2)

    def test_identity_size_and_batch(self):
        K = intrinsics_from_fov(60.0, 30, 40, dtype=torch.float64)
        torch.testing.assert_close(scale_intrinsics(K, (30, 40), (30, 40)), K, rtol=0, atol=0)
        batched = torch.stack([K, 2 * K])
        scaled = scale_intrinsics(batched, (30, 40), (15, 20))
        assert scaled.shape == (2, 3, 3) and scaled.dtype == torch.float64
        torch.testing.assert_close(scaled[1], scale_intrinsics(2 * K, (30, 40), (15, 20)))

    def test_the_fov_intrinsics_of_the_resized_image(self):
        # Square pixels and the centre principal point stay so: the intrinsics of the same fov at the new size.
        K = intrinsics_from_fov(60.0, 120, 160, dtype=torch.float64)
        torch.testing.assert_close(
            scale_intrinsics(K, (120, 160), (60, 80)), intrinsics_from_fov(60.0, 60, 80, dtype=torch.float64)
        )


def so3_matrix(params: torch.Tensor) -> torch.Tensor:
    """``So3.exp(params).matrix()``, the reference rotation matrices."""
    from kornia.geometry.liegroup import So3

    return So3.exp(params).matrix()


class TestCheckedOnce:
    """``Rotation(K)`` checks ``K``; the models the solver derives from it (``to``, ``select``, ``in_frame``) do not
    check again (each check is a GPU sync)."""

    def test_derived_models_skip_the_checks(self, monkeypatch):
        warp = rotation_warp(batch=3)
        calls = []
        real_isfinite = torch.isfinite

        def counting_isfinite(x):
            calls.append(1)
            return real_isfinite(x)

        monkeypatch.setattr(rotation_module.torch, "isfinite", counting_isfinite)
        frame = torch.tensor([[2.0, 0.0, 0.5], [0.0, 2.0, 0.5], [0.0, 0.0, 1.0]], dtype=torch.float64)
        derived = [warp.to(dtype=torch.float32), warp.select(torch.tensor([0, 2])), warp.in_frame(frame)]
        assert calls == []
        assert all(type(model) is Rotation for model in derived)
        Rotation(warp.K)
        assert calls == [1]

    def test_derived_models_are_the_same_as_checked_ones(self):
        warp = rotation_warp(batch=3)
        frame = torch.tensor([[2.0, 0.0, 0.5], [0.0, 2.0, 0.5], [0.0, 0.0, 1.0]], dtype=torch.float64)
        torch.testing.assert_close(warp.in_frame(frame).K, Rotation(torch.linalg.inv(frame) @ warp.K).K)
        torch.testing.assert_close(warp.select(torch.tensor([2, 0])).K, warp.K[[2, 0]])
        assert warp.to(dtype=torch.float32).K.dtype == torch.float32

    def test_no_check_params(self):
        assert not hasattr(Homography(), "check_params")

    def test_the_inverse_of_k_follows_k(self):
        """``matrix`` inverts ``K`` once and reuses it, but not once ``K`` is edited in place or replaced, and not
        for a ``K`` that is learnt (requires grad) or an inference tensor."""
        warp = Rotation(intrinsics_from_fov(60.0, 32, 32).double())
        params = torch.tensor([[0.1, 0.2, -0.3]], dtype=torch.float64)

        def expected(k):
            return k @ so3_matrix(params) @ torch.linalg.inv(k)

        torch.testing.assert_close(warp.matrix(params), expected(warp.K[None]))
        warp.K[0, 0] = 40.0  # in place
        torch.testing.assert_close(warp.matrix(params), expected(warp.K[None]))
        warp.K = intrinsics_from_fov(30.0, 32, 32).double()  # replaced
        torch.testing.assert_close(warp.matrix(params), expected(warp.K[None]))
        learnt = Rotation(warp.K.clone().requires_grad_())
        learnt.matrix(params).sum().backward()
        learnt.matrix(params).sum().backward()  # a second graph of its own, not the first one's inverse
        assert learnt.K.grad is not None and torch.isfinite(learnt.K.grad).all()
        with torch.inference_mode():  # an inference tensor has no version counter to key the cache on
            frozen = Rotation(intrinsics_from_fov(45.0, 32, 32).double())
            torch.testing.assert_close(frozen.matrix(params), expected(frozen.K[None]))


class TestClosedFormSO3:
    """kornia_lk.warps.so3 against kornia's So3, the reference it replaces in the solver's loop."""

    @staticmethod
    def _axis_angles(dtype):
        generator = torch.Generator().manual_seed(0)
        scales = [1e-9, 1e-5, 1e-3, 1e-2, 0.1, 1.0, 2.5]
        samples = [torch.randn(200, 3, generator=generator, dtype=dtype) * s for s in scales]
        axes = torch.randn(50, 3, generator=generator, dtype=dtype)
        samples.append(axes / axes.norm(dim=-1, keepdim=True) * (torch.pi - 1e-3))  # near pi
        samples.append(torch.zeros(1, 3, dtype=dtype))
        return torch.cat(samples)

    @pytest.mark.parametrize(("dtype", "tol"), [(torch.float64, 1e-12), (torch.float32, 5e-6)])
    def test_matches_kornia_so3(self, dtype, tol):
        from kornia.geometry.liegroup import So3

        from kornia_lk.warps import so3

        w = self._axis_angles(dtype)
        delta = 0.1 * torch.randn(w.shape, generator=torch.Generator().manual_seed(1), dtype=dtype)
        torch.testing.assert_close(so3.rotation_matrix(w), So3.exp(w).matrix(), atol=tol, rtol=0)
        ours = so3.compose_inverse(w, delta)
        theirs = (So3.exp(w) * So3.exp(delta).inverse()).log()
        torch.testing.assert_close(so3.rotation_matrix(ours), So3.exp(theirs).matrix(), atol=tol, rtol=0)
        inside = w.norm(dim=-1) < 3.0
        torch.testing.assert_close(so3.log_quaternion(so3.exp_quaternion(w))[inside], w[inside], atol=tol, rtol=0)

    def test_gradients_are_finite_and_correct_at_and_near_identity(self):
        from kornia_lk.warps import so3

        for w in (torch.zeros(2, 3), 1e-6 * torch.ones(2, 3), torch.tensor([[0.3, -0.2, 0.1], [1.0, 2.0, -0.5]])):
            w = w.double().requires_grad_()
            assert torch.autograd.gradcheck(so3.rotation_matrix, (w,))
            delta = (0.5 * w.detach() + 0.01).requires_grad_()
            assert torch.autograd.gradcheck(so3.compose_inverse, (w, delta))

    def test_rotation_warp_uses_it(self):
        from kornia.geometry.liegroup import So3

        warp = Rotation(intrinsics_from_fov(60.0, 32, 32).double())
        params, delta = torch.tensor([[0.1, 0.2, -0.3]]).double(), torch.tensor([[0.01, -0.02, 0.0]]).double()
        expected = (So3.exp(params) * So3.exp(delta).inverse()).log()
        torch.testing.assert_close(warp.compose_inverse(params, delta), expected)
