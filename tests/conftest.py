"""Shared fixtures for the tests."""

from __future__ import annotations

import pytest
import torch
from helpers import bundled_image, bundled_matrix


@pytest.fixture(scope="session")
def graf() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    return bundled_image("graf1.jpg"), bundled_image("graf2.jpg"), bundled_matrix("graf_H1to2.txt")


@pytest.fixture(scope="session")
def leuven() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    return bundled_image("leuven1.jpg"), bundled_image("leuven4.jpg"), bundled_matrix("leuven_H1to4.txt")
