"""Several sampling seeds in one batch, each drawing from its own generator.

``clad-eval`` samples every window with S seeds. One network call on S x B rows is much faster
than S calls on B rows, but one generator for all of them would draw other numbers than S
separate calls did. A :class:`SeedBatch` keeps the S generators: every tensor a planner draws
through :func:`randn` with it has S blocks of rows, block s drawn from generator s exactly as an
unbatched call of B rows with that generator draws it. Each generator sees its draws in the
order the unbatched call makes them (initial noise, then each step's), so the plans of every
seed stay what they were; ``tests/clad/test_seeds.py`` checks them bitwise against one call per
seed on the CPU.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

# a window batch whose size is not a multiple of this is sampled one seed at a time: at other
# sizes the CPU kernels of one row's convolution may round differently in a batch of S x B rows
ALIGN = 16


@dataclass(frozen=True)
class SeedBatch:
    """The generators of S seeds sampling the same B windows: rows [s·B, (s+1)·B) are seed s's."""

    generators: tuple[torch.Generator, ...]

    def __len__(self) -> int:
        return len(self.generators)

    def repeat(self, x: torch.Tensor) -> torch.Tensor:
        """x [B, ...] -> [S·B, ...]: the rows of every seed (seed-major)."""
        return x.repeat(len(self), *([1] * (x.dim() - 1)))

    def split(self, x: torch.Tensor) -> list[torch.Tensor]:
        """[S·B, ...] -> S tensors [B, ...], seed by seed."""
        return list(x.chunk(len(self)))


Generators = torch.Generator | SeedBatch | None


def expand(generator: Generators, x: torch.Tensor) -> torch.Tensor:
    """``x`` [B, ...] computed once (no noise in it), as the rows of every seed of ``generator``."""
    return generator.repeat(x) if isinstance(generator, SeedBatch) else x


def randn(
    shape: tuple[int, ...], generator: Generators, device: torch.device, dtype: torch.dtype
) -> torch.Tensor:
    """Standard normal ``shape``; with a SeedBatch, block s from generator s (``shape[0]`` is
    S·B rows)."""
    if not isinstance(generator, SeedBatch):
        return torch.randn(shape, generator=generator, device=device, dtype=dtype)
    rows, rest = shape[0] // len(generator), shape[1:]
    return torch.cat(
        [
            torch.randn((rows, *rest), generator=g, device=device, dtype=dtype)
            for g in generator.generators
        ]
    )
