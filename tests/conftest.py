"""Shared fixtures for the tests."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
import torch
from helpers import bundled_image, bundled_matrix


@pytest.fixture(scope="module")
def one_thread() -> Iterator[None]:
    """One torch thread for a module's tests (``pytestmark = pytest.mark.usefixtures("one_thread")``): the machine's
    cores are shared, and on small images one thread is faster than two contended ones."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="session")
def graf() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    return bundled_image("graf1.jpg"), bundled_image("graf2.jpg"), bundled_matrix("graf_H1to2.txt")


@pytest.fixture(scope="session")
def leuven() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    return bundled_image("leuven1.jpg"), bundled_image("leuven4.jpg"), bundled_matrix("leuven_H1to4.txt")
