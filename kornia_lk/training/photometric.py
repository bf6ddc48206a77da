"""The photometric change of a training pair's reference: lighting, colour, blur and noise from kornia.augmentation.

Every effect keeps the geometry (the blurs have symmetric kernels, so the ground-truth warp stays exact to the
pixel centre). Random draws come from the global torch generator, as in kornia; the datasets seed it per item
inside :func:`torch.random.fork_rng`.
"""

from __future__ import annotations

import math

import kornia.augmentation as K
from torch import Tensor, nn

from kornia_lk.checks import check_images, check_number

__all__ = ["Photometric"]


class Photometric(nn.Module):
    """A strong but realistic change of lighting for ``(B, 3, H, W)`` RGB images in ``[0, 1]``.

    Applied in this order, each to each image with its own probability:

    1. colour (``p_color``): :class:`kornia.augmentation.ColorJitter`, brightness and contrast factors in
       ``1 -+ 0.4 strength``, saturation in ``1 -+ 0.4 strength``, hue shifts up to ``0.05 strength``;
    2. gamma (``p_gamma``): :class:`~kornia.augmentation.RandomGamma`, ``gamma`` in
       ``[exp(-0.6 strength), exp(0.6 strength)]`` (0.55 to 1.8 at strength 1);
    3. illumination (``p_illumination``, each of three): a linear ramp from an edge and one from a corner
       (:class:`~kornia.augmentation.RandomLinearIllumination`, ``RandomLinearCornerIllumination``) and a Gaussian
       spot (:class:`~kornia.augmentation.RandomGaussianIllumination`), gains up to ``0.3 strength``, brightening or
       darkening;
    4. shadows (``p_shadow``): :class:`~kornia.augmentation.RandomPlasmaShadow`, fractal shade of up to
       ``0.5 strength`` over up to 40% of the image;
    5. blur (``p_blur``): :class:`~kornia.augmentation.RandomGaussianBlur`, sigma in ``[0.1, 1.2]`` pixels, and
       (``p_motion_blur``) :class:`~kornia.augmentation.RandomMotionBlur`, 3-7 pixel kernels in any direction,
       centred (``direction=0``), reflected at the borders;
    6. noise (``p_noise``): :class:`~kornia.augmentation.RandomGaussianNoise`, standard deviation ``0.02 strength``.

    The output is clamped to ``[0, 1]``.

    Args:
        strength: scale of the lighting, colour and noise ranges, in ``[0, 3]`` (blur is not scaled).
        p_color: probability of the colour change.
        p_gamma: probability of the gamma change.
        p_illumination: probability of each of the three illumination fields.
        p_shadow: probability of the fractal shadow.
        p_blur: probability of the Gaussian blur.
        p_motion_blur: probability of the motion blur.
        p_noise: probability of the Gaussian noise.

    Shape:
        - Input: ``(B, 3, H, W)`` float in ``[0, 1]``.
        - Output: ``(B, 3, H, W)``, same dtype and device.

    Example:
        >>> import torch
        >>> _ = torch.manual_seed(0)
        >>> image = torch.rand(2, 3, 32, 32)
        >>> changed = Photometric()(image)
        >>> changed.shape, bool(changed.min() >= 0) and bool(changed.max() <= 1)
        (torch.Size([2, 3, 32, 32]), True)
    """

    def __init__(
        self,
        strength: float = 1.0,
        p_color: float = 0.8,
        p_gamma: float = 0.5,
        p_illumination: float = 0.3,
        p_shadow: float = 0.25,
        p_blur: float = 0.2,
        p_motion_blur: float = 0.1,
        p_noise: float = 0.3,
    ) -> None:
        super().__init__()
        s = check_number(strength, "strength", minimum=0.0, maximum=3.0)
        p = {
            name: check_number(value, name, minimum=0.0, maximum=1.0)
            for name, value in (
                ("p_color", p_color),
                ("p_gamma", p_gamma),
                ("p_illumination", p_illumination),
                ("p_shadow", p_shadow),
                ("p_blur", p_blur),
                ("p_motion_blur", p_motion_blur),
                ("p_noise", p_noise),
            )
        }
        self.strength = s
        gain = (0.05 * s, min(0.3 * s, 1.0))
        self.augmentations = nn.Sequential(
            K.ColorJitter(brightness=0.4 * s, contrast=0.4 * s, saturation=0.4 * s, hue=0.05 * s, p=p["p_color"]),
            K.RandomGamma(gamma=(math.exp(-0.6 * s), math.exp(0.6 * s)), p=p["p_gamma"]),
            K.RandomLinearIllumination(gain=gain, p=p["p_illumination"]),
            K.RandomLinearCornerIllumination(gain=gain, p=p["p_illumination"]),
            K.RandomGaussianIllumination(gain=gain, p=p["p_illumination"]),
            K.RandomPlasmaShadow(
                shade_intensity=(-min(0.5 * s, 1.0), -0.1 * min(s, 1.0)), shade_quantity=(0.0, 0.4), p=p["p_shadow"]
            ),
            K.RandomGaussianBlur(kernel_size=7, sigma=(0.1, 1.2), p=p["p_blur"]),
            K.RandomMotionBlur(
                kernel_size=(3, 7),
                angle=(-180.0, 180.0),
                direction=0.0,
                border_type="reflect",
                resample="bilinear",
                p=p["p_motion_blur"],
            ),
            K.RandomGaussianNoise(std=0.02 * s, p=p["p_noise"]),
        )

    def forward(self, images: Tensor) -> Tensor:
        check_images(images, "images", channels=(3,))
        return self.augmentations(images).clamp(0.0, 1.0).to(images.dtype)

    def extra_repr(self) -> str:
        return f"strength={self.strength:g}"
